"""Transformer building blocks shared by EDAR's encoder and decoder.

Pre-norm blocks with RMSNorm everywhere (paper, Appendix A) and a GELU
feed-forward with a configurable expansion ratio. Attention masks are boolean,
``True`` meaning "may attend", the convention of
:func:`torch.nn.functional.scaled_dot_product_attention`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SelfAttention", "FeedForward", "TransformerBlock", "DualBranchBlock", "explicit_attention"]

KeyValue = tuple[torch.Tensor, torch.Tensor]  # an attention layer's keys and values, (B, heads, L, D / heads) each

_EXPLICIT_ATTENTION = False  # a plain global, not a ContextVar: Dynamo guards on it where it cannot trace a ContextVar


@contextlib.contextmanager
def explicit_attention() -> Iterator[None]:
    """Attention as ``softmax(q k^T / sqrt(d) + mask) v`` written out, instead of ``scaled_dot_product_attention``.

    For tracing the batch-1 inference paths ahead of time (:func:`edar_rl.compilation.compile_ahead_of_time`):
    AOTInductor calls ATen's CPU flash-attention kernel for ``scaled_dot_product_attention``, a library
    call whose set-up dominates at a dozen tokens, while the written-out products, mask and softmax
    compile into the runner's own loops (with the small-GEMM kernels of ``SMALL_GEMM_OPTIONS``, the EDAR
    decode 240 -> 141 us per call on one core: ``benchmarks/bench_inference.py --alone``). Same values up
    to float rounding. Process-wide while it lasts (an eager call in another thread meanwhile computes the
    same attention the written-out way).
    """
    global _EXPLICIT_ATTENTION
    previous, _EXPLICIT_ATTENTION = _EXPLICIT_ATTENTION, True
    try:
        yield
    finally:
        _EXPLICIT_ATTENTION = previous


def _attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if not _EXPLICIT_ATTENTION:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    scores = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(q.shape[-1]))  # (B, heads, Lq, Lk)
    if mask is not None:  # boolean: True = may attend; a float mask is added, as SDPA does
        scores = scores.masked_fill(~mask, float("-inf")) if mask.dtype == torch.bool else scores + mask
    return scores.softmax(-1) @ v


class SelfAttention(nn.Module):
    """Multi-head self-attention with an optional boolean mask.

    Shape:
        - x: ``(B, L, D)``
        - mask: ``(L, L)`` bool, ``True`` where query row may attend key column.
        - output: ``(B, L, D)``
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"hidden dim {dim} must be divisible by num_heads {num_heads}.")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def project(self, x: torch.Tensor) -> tuple[torch.Tensor, KeyValue]:
        """Queries, keys and values of ``x``.

        Shape:
            - x: ``(B, L, D)`` -> queries ``(B, heads, L, D / heads)`` and keys/values of that shape
        """
        B, L, D = x.shape
        qkv = self.qkv(x).view(B, L, 3, self.num_heads, D // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, L, D/heads)
        return q, (k, v)

    def attend(
        self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Attention of the queries over the keys/values, then the output projection.

        Shape:
            - q: ``(B, heads, Lq, Dh)``; k, v: ``(B, heads, Lk, Dh)``; mask ``(Lq, Lk)`` or ``None``
            - output: ``(B, Lq, heads * Dh)``
        """
        if q.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            # CPU bf16 attention is slower than fp32 at these lengths (fwd+bwd of 64x4x28x32: flash 58-79 ms
            # vs 13 ms fp32, benchmarks/RESULTS.md §3.1): under CPU autocast attention runs in fp32.
            with torch.autocast("cpu", enabled=False):
                out = _attention(q.float(), k.float(), v.float(), mask)
        else:
            out = _attention(q, k, v, mask)  # (B, heads, Lq, Dh)
        B, _, Lq, _ = q.shape
        return self.proj(out.transpose(1, 2).reshape(B, Lq, -1))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, *, past_kv: KeyValue | None = None
                ) -> torch.Tensor:
        """Self-attention of ``x``; with ``past_kv`` the queries also attend to cached prefix keys/values.

        Shape:
            - x: ``(B, L, D)``; past_kv: two ``(B, heads, P, D / heads)``; mask ``(L, P + L)`` or ``None``
            - output: ``(B, L, D)``
        """
        q, (k, v) = self.project(x)
        if past_kv is not None:
            k = torch.cat([past_kv[0], k], dim=2)  # (B, heads, P + L, Dh)
            v = torch.cat([past_kv[1], v], dim=2)
        return self.attend(q, k, v, mask)


class FeedForward(nn.Module):
    """Position-wise MLP ``D -> ratio*D -> D`` with GELU.

    Shape:
        - x: ``(B, L, D)`` -> ``(B, L, D)``
    """

    def __init__(self, dim: int, ratio: int = 4) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, ratio * dim)
        self.fc2 = nn.Linear(ratio * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class TransformerBlock(nn.Module):
    """Pre-norm block: ``x + Attn(RMSNorm(x))`` then ``x + FFN(RMSNorm(x))``.

    Shape:
        - x: ``(B, L, D)``, mask ``(L, L)`` bool or ``None`` -> ``(B, L, D)``
    """

    def __init__(self, dim: int, num_heads: int, ffn_ratio: int = 4) -> None:
        super().__init__()
        self.norm_attn = nn.RMSNorm(dim)
        self.attn = SelfAttention(dim, num_heads)
        self.norm_ffn = nn.RMSNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, *, past_kv: KeyValue | None = None,
                modulation: torch.Tensor | None = None) -> torch.Tensor:
        """The block; ``modulation`` ``(B, 6, D)`` (shift, scale, gate of the attention, then of the FFN)
        conditions it adaLN-style: ``x + (1 + gate) * Attn(RMSNorm(x) * (1 + scale) + shift)``, the same for
        the FFN. All-zero modulation is the plain block (how :class:`~edar_rl.policies.FlowTransformer`
        initialises it)."""
        if modulation is None:
            x = x + self.attn(self.norm_attn(x), mask, past_kv=past_kv)
            return x + self.ffn(self.norm_ffn(x))
        shift1, scale1, gate1, shift2, scale2, gate2 = modulation[:, :, None].unbind(1)  # each (B, 1, D)
        x = x + (1 + gate1) * self.attn(self.norm_attn(x) * (1 + scale1) + shift1, mask, past_kv=past_kv)
        return x + (1 + gate2) * self.ffn(self.norm_ffn(x) * (1 + scale2) + shift2)

    def key_value(self, x: torch.Tensor) -> KeyValue:
        """The keys and values this block's attention computes for ``x`` (what a prefix cache stores).

        Shape:
            - x: ``(B, L, D)`` -> two ``(B, heads, L, D / heads)``
        """
        return self.attn.project(self.norm_attn(x))[1]

    def forward_with_kv(self, x: torch.Tensor) -> tuple[torch.Tensor, KeyValue]:
        """Unmasked :meth:`forward` that also returns its keys and values (one projection for both).

        Shape:
            - x: ``(B, L, D)`` -> ``(B, L, D)`` and two ``(B, heads, L, D / heads)``
        """
        q, (k, v) = self.attn.project(self.norm_attn(x))
        x = x + self.attn.attend(q, k, v)
        return x + self.ffn(self.norm_ffn(x)), (k, v)


class DualBranchBlock(nn.Module):
    """EDAR decoder layer: one shared self-attention, token-type feed-forward branches.

    The first ``num_action_positions`` tokens (latent tokens and action queries)
    go through ``FFN_act``, the rest (visual positions) through ``FFN_vis``
    (paper, Eq. "Dual-target decoding"). Token types are contiguous, so the
    split is a slice rather than a gather.

    Shape:
        - x: ``(B, L, D)`` with ``L = num_action_positions + num_visual_positions``
        - mask: ``(L, L)`` bool or ``None``
        - output: ``(B, L, D)``
    """

    def __init__(self, dim: int, num_heads: int, ffn_ratio: int, num_action_positions: int) -> None:
        super().__init__()
        self.num_action_positions = num_action_positions
        self.norm_attn = nn.RMSNorm(dim)
        self.attn = SelfAttention(dim, num_heads)
        self.norm_act = nn.RMSNorm(dim)
        self.ffn_act = FeedForward(dim, ffn_ratio)
        self.norm_vis = nn.RMSNorm(dim)
        self.ffn_vis = FeedForward(dim, ffn_ratio)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm_attn(x), mask)
        n = self.num_action_positions
        x_act, x_vis = x[:, :n], x[:, n:]  # (B, K+H, D), (B, N, D)
        x_act = x_act + self.ffn_act(self.norm_act(x_act))
        x_vis = x_vis + self.ffn_vis(self.norm_vis(x_vis))
        return torch.cat([x_act, x_vis], dim=1)
