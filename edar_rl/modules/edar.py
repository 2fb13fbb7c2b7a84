"""EDAR: the encoder ``f_θ`` and the dual-branch decoder ``g_φ`` as plain modules.

Paper: *Environment-Dependent Action Representations for Robotic Manipulation*,
Method ("Environment-Dependent Representation Learning", "Dual-Target Decoding")
and Appendix A ("Architecture").

Encoder (bidirectional attention over all tokens)::

    Z_t = f_θ([A_t; R; X_t])          # outputs at the K register positions

Decoder, token layout ``[Π_z(Z_t); V; Π_x(X_t)]`` (K latent tokens, H action
queries, N visual positions)::

    (Â_t, X̂_{t+H}) = g_φ(Z_t, V, X_t)
    every layer: shared self-attention, FFN_act on latent/query positions,
                 FFN_vis on visual positions; heads o_act (queries), o_vis (visual)

Decisions where the paper leaves a choice, each with its reason:

* **Decoder mask** (``decoder_mask``). Default ``"appendix_a"``, the paper's final
  design: visual positions attend to every token; action queries attend to the
  latent tokens and causally to earlier (and their own) action queries, never to
  later queries or visual positions; latent positions attend to latent tokens
  only, so that with this mask **decoding actions needs only Z** (the env
  transform decodes without visual tokens). ``"main_text"`` is the Method
  section's plain shared attention: every token attends to every token, so
  actions do read ``X_t``. The main text writes no action queries; we keep ``V``
  in both variants because K latent tokens must become H actions somehow, and
  queries are how Appendix A does it.
* **Variants** are flags of one config, so ablations share every other line of
  code (:data:`VARIANTS`): ``no_context`` (encoder without ``X_t``),
  ``no_future`` (λ=0: no visual branch at all), ``single_decoder`` (one FFN for
  both token types), ``two_decoders`` (separate action and visual decoders, no
  shared attention) and ``action_only``.
* **The action-only baseline** (the paper's "environment-independent VAE"): no
  visual tokens anywhere, trained on action reconstruction alone. The paper does
  not say whether it has a KL term; ours is a deterministic autoencoder (no KL,
  no sampling), so that the *only* difference to EDAR is the environment — a KL
  term would also change the latent scale and the policy's target. We name it
  ``action_only`` rather than "VAE" for that reason.
* When the decoder gets no context but must predict the future
  (``decoder_context=False, predict_future=True``), the visual positions are N
  learnable query tokens: the future is then predicted from the latent alone —
  the probe used to show what an environment-independent latent cannot explain.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import nn

from edar_rl.modules.blocks import DualBranchBlock, TransformerBlock

__all__ = ["EDARConfig", "EDAR", "PRESETS", "VARIANTS", "DecoderMask"]

DecoderMask = Literal["appendix_a", "main_text"]

#: Size presets. ``paper``: Appendix A (8 + 8 layers, hidden 512, 8 heads, FFN 4x, K=4).
#: The CPU presets keep the same structure at sizes that train in minutes on 2 cores.
PRESETS: dict[str, dict[str, int]] = {
    "paper": dict(hidden_dim=512, num_heads=8, encoder_layers=8, decoder_layers=8, ffn_ratio=4, num_latent_tokens=4),
    "cpu_small": dict(hidden_dim=96, num_heads=4, encoder_layers=2, decoder_layers=2, ffn_ratio=2, num_latent_tokens=4),
    "cpu_tiny": dict(hidden_dim=64, num_heads=4, encoder_layers=1, decoder_layers=1, ffn_ratio=2, num_latent_tokens=4),
}

#: The paper's ablations (Table "Ablation study") and its action-only baseline, as config flags.
VARIANTS: dict[str, dict[str, Any]] = {
    "edar": {},
    "no_context": dict(encoder_context=False),
    "no_future": dict(predict_future=False),
    "single_decoder": dict(decoder_ffn="shared"),
    "two_decoders": dict(decoder_attention="separate"),
    "action_only": dict(encoder_context=False, decoder_context=False, predict_future=False),
}


@dataclass
class EDARConfig:
    """Everything that defines an EDAR model; stored verbatim in checkpoints.

    Args:
        action_dim: ``A``, dimension of one robot action.
        chunk_size: ``H``, actions per chunk.
        context_dim: ``D``, feature dimension of one context (visual) token.
        num_context_tokens: ``N``, context tokens per sample (all views together).
        latent_dim: ``d_latent``; ``None`` means ``action_dim`` (paper, Appendix A).
        num_latent_tokens: ``K`` register/latent tokens.
        hidden_dim, num_heads, encoder_layers, decoder_layers, ffn_ratio: sizes.
        encoder_context: the encoder sees ``X_t`` (False: "w/o Enc. env. ctx.").
        decoder_context: the decoder's visual positions are ``Π_x(X_t)``
            (False: learnable queries, see module docstring).
        predict_future: the decoder has a visual branch predicting ``X_{t+H}``.
        decoder_ffn: ``"split"`` (FFN_act / FFN_vis) or ``"shared"`` (single decoder).
        decoder_attention: ``"shared"`` (one decoder) or ``"separate"`` (two decoders).
        decoder_mask: ``"appendix_a"`` or ``"main_text"``.
        variant: a name from :data:`VARIANTS`, informative only (flags decide).
        preset: a name from :data:`PRESETS`, informative only.
    """

    action_dim: int
    chunk_size: int
    context_dim: int
    num_context_tokens: int
    latent_dim: int | None = None
    num_latent_tokens: int = 4
    hidden_dim: int = 128
    num_heads: int = 4
    encoder_layers: int = 2
    decoder_layers: int = 2
    ffn_ratio: int = 4
    encoder_context: bool = True
    decoder_context: bool = True
    predict_future: bool = True
    decoder_ffn: Literal["split", "shared"] = "split"
    decoder_attention: Literal["shared", "separate"] = "shared"
    decoder_mask: DecoderMask = "appendix_a"
    variant: str = "edar"
    preset: str = "custom"
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.latent_dim is None:
            self.latent_dim = self.action_dim
        for name in ("action_dim", "chunk_size", "context_dim", "num_context_tokens", "num_latent_tokens"):
            if getattr(self, name) <= 0:
                raise ValueError(f"EDARConfig.{name} must be positive, got {getattr(self, name)}.")
        if self.decoder_ffn not in ("split", "shared"):
            raise ValueError(f"decoder_ffn must be 'split' or 'shared', got {self.decoder_ffn!r}.")
        if self.decoder_attention not in ("shared", "separate"):
            raise ValueError(f"decoder_attention must be 'shared' or 'separate', got {self.decoder_attention!r}.")
        if self.decoder_mask not in ("appendix_a", "main_text"):
            raise ValueError(f"decoder_mask must be 'appendix_a' or 'main_text', got {self.decoder_mask!r}.")

    @classmethod
    def from_preset(cls, preset: str, *, variant: str = "edar", **kwargs: Any) -> EDARConfig:
        """Build a config from a size preset and a variant name, overridden by ``kwargs``.

        Examples:
            >>> cfg = EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=16,
            ...                              context_dim=32, num_context_tokens=8)
            >>> cfg.latent_dim
            4
        """
        if preset not in PRESETS:
            raise ValueError(f"Unknown EDAR preset {preset!r}; valid presets: {sorted(PRESETS)}.")
        if variant not in VARIANTS:
            raise ValueError(f"Unknown EDAR variant {variant!r}; valid variants: {sorted(VARIANTS)}.")
        values: dict[str, Any] = {**PRESETS[preset], **VARIANTS[variant], "variant": variant, "preset": preset}
        values.update(kwargs)
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> EDARConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(
                f"EDAR config has unknown fields {unknown}: it was written by a different edar_rl version. "
                f"Known fields: {sorted(known)}."
            )
        return cls(**values)

    @property
    def uses_context(self) -> bool:
        """Whether any part of the model reads ``X_t``."""
        return self.encoder_context or (self.decoder_context and self.predict_future) or (
            self.decoder_context and self.decoder_mask == "main_text"
        )


def _decoder_mask(num_latent: int, chunk: int, num_visual: int, mode: DecoderMask) -> torch.Tensor:
    """Boolean ``(L, L)`` mask over ``[Z (K); V (H); X (N)]``, ``True`` = may attend.

    ``appendix_a``: latent rows see latents; query row ``i`` sees latents and
    queries ``<= i``; visual rows see everything. ``main_text``: all-to-all.
    """
    K, H, N = num_latent, chunk, num_visual
    L = K + H + N
    if mode == "main_text":
        return torch.ones(L, L, dtype=torch.bool)
    mask = torch.zeros(L, L, dtype=torch.bool)
    mask[:K, :K] = True
    mask[K : K + H, :K] = True
    mask[K : K + H, K : K + H] = torch.tril(torch.ones(H, H, dtype=torch.bool))
    mask[K + H :, :] = True
    return mask


class _Encoder(nn.Module):
    """``f_θ``: bidirectional transformer over ``[A_t; R; X_t]``.

    Shape:
        - actions: ``(B, H, A)``, context: ``(B, N, D)`` or ``None``
        - output: ``(B, K, d_latent)``
    """

    def __init__(self, cfg: EDARConfig) -> None:
        super().__init__()
        d = cfg.hidden_dim
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.action_pos = nn.Parameter(torch.randn(cfg.chunk_size, d) * 0.02)
        self.registers = nn.Parameter(torch.randn(cfg.num_latent_tokens, d) * 0.02)
        self.context_in = nn.Linear(cfg.context_dim, d) if cfg.encoder_context else None
        self.context_pos = nn.Parameter(torch.randn(cfg.num_context_tokens, d) * 0.02) if cfg.encoder_context else None
        self.blocks = nn.ModuleList(TransformerBlock(d, cfg.num_heads, cfg.ffn_ratio) for _ in range(cfg.encoder_layers))
        self.norm = nn.RMSNorm(d)
        self.latent_out = nn.Linear(d, cfg.latent_dim)
        self.chunk_size = cfg.chunk_size
        self.num_latent_tokens = cfg.num_latent_tokens

    def forward(self, actions: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        B = actions.shape[0]
        tokens = [self.action_in(actions) + self.action_pos, self.registers.expand(B, -1, -1)]  # (B, H, d), (B, K, d)
        if self.context_in is not None:
            tokens.append(self.context_in(context) + self.context_pos)  # (B, N, d)
        y = torch.cat(tokens, dim=1)
        for block in self.blocks:
            y = block(y)  # bidirectional: no mask (Appendix A)
        H, K = self.chunk_size, self.num_latent_tokens
        return self.latent_out(self.norm(y[:, H : H + K]))  # (B, K, d_latent)


class _Decoder(nn.Module):
    """``g_φ`` with one token sequence ``[Π_z(Z); V; visual]`` and shared attention.

    With ``predict_future=False`` the visual positions are absent (``N = 0``)
    unless the main-text mask lets actions read the context.

    Shape:
        - z: ``(B, K, d_latent)``, context ``(B, N, D)`` or ``None``,
          queries ``(B, H, hidden)`` or ``None`` (defaults to the learned ``V``)
        - output: ``(B, H, A)`` and ``(B, N, D)`` or ``None``
    """

    def __init__(self, cfg: EDARConfig, *, with_actions: bool = True, with_visual: bool | None = None) -> None:
        super().__init__()
        d = cfg.hidden_dim
        K, H, N = cfg.num_latent_tokens, cfg.chunk_size, cfg.num_context_tokens
        self.with_actions = with_actions
        self.predict_future = cfg.predict_future if with_visual is None else with_visual
        # Visual positions exist when they are predicted, or when the main-text
        # mask lets the action queries read the current scene.
        main_text_ctx = cfg.decoder_mask == "main_text" and cfg.decoder_context and with_actions
        self.has_visual = self.predict_future or main_text_ctx
        self.visual_from_context = cfg.decoder_context and self.has_visual
        self.K, self.H = K, H if with_actions else 0
        self.N = N if self.has_visual else 0

        self.latent_in = nn.Linear(cfg.latent_dim, d)
        self.latent_pos = nn.Parameter(torch.randn(K, d) * 0.02)
        self.action_queries = nn.Parameter(torch.randn(H, d) * 0.02) if with_actions else None
        if self.visual_from_context:
            self.context_in = nn.Linear(cfg.context_dim, d)
            self.visual_pos = nn.Parameter(torch.randn(N, d) * 0.02)
        elif self.has_visual:
            self.context_in = None
            self.visual_pos = nn.Parameter(torch.randn(N, d) * 0.02)  # learnable visual queries
        else:
            self.context_in, self.visual_pos = None, None

        split = cfg.decoder_ffn == "split" and self.has_visual and with_actions
        if split:
            self.blocks = nn.ModuleList(
                DualBranchBlock(d, cfg.num_heads, cfg.ffn_ratio, num_action_positions=self.K + self.H)
                for _ in range(cfg.decoder_layers)
            )
        else:
            self.blocks = nn.ModuleList(
                TransformerBlock(d, cfg.num_heads, cfg.ffn_ratio) for _ in range(cfg.decoder_layers)
            )
        self.norm = nn.RMSNorm(d)
        self.action_out = nn.Linear(d, cfg.action_dim) if with_actions else None  # o_act
        self.visual_out = nn.Linear(d, cfg.context_dim) if self.predict_future else None  # o_vis
        self.register_buffer("mask", _decoder_mask(self.K, self.H, self.N, cfg.decoder_mask), persistent=False)

    def forward(
        self,
        z: torch.Tensor,
        context: torch.Tensor | None,
        queries: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        B = z.shape[0]
        tokens = [self.latent_in(z) + self.latent_pos]  # (B, K, d)
        if self.with_actions:
            tokens.append(self.action_queries.expand(B, -1, -1) if queries is None else queries)  # (B, H, d)
        if self.visual_from_context:
            tokens.append(self.context_in(context) + self.visual_pos)  # (B, N, d)
        elif self.has_visual:
            tokens.append(self.visual_pos.expand(B, -1, -1))
        y = torch.cat(tokens, dim=1)
        for block in self.blocks:
            y = block(y, self.mask)
        y = self.norm(y)
        K, H = self.K, self.H
        actions = self.action_out(y[:, K : K + H]) if self.with_actions else None  # (B, H, A)
        future = self.visual_out(y[:, K + H :]) if self.predict_future else None  # (B, N, D)
        return actions, future


class EDAR(nn.Module):
    """Environment-Dependent Action Representation: encoder + dual-target decoder.

    Works on **normalised** action chunks (statistics live with the dataset and
    in :attr:`metadata` of a checkpoint). Pure tensors in, pure tensors out; the
    TensorDict wrappers are in :mod:`edar_rl.modules.wrappers`.

    Args:
        config: an :class:`EDARConfig`.
        metadata: free JSON-safe information stored with checkpoints
            (normalisation statistics, encoder identity, dataset, ...).

    Shape:
        - actions: ``(B, H, A)``; context: ``(B, N, D)``
        - latent ``Z``: ``(B, K, d_latent)``

    Examples:
        >>> cfg = EDARConfig.from_preset("cpu_tiny", action_dim=4, chunk_size=16,
        ...                              context_dim=32, num_context_tokens=8)
        >>> edar = EDAR(cfg)
        >>> z = edar.encode(torch.zeros(2, 16, 4), torch.zeros(2, 8, 32))
        >>> a_hat, x_hat = edar.decode(z, torch.zeros(2, 8, 32))
        >>> tuple(z.shape), tuple(a_hat.shape), tuple(x_hat.shape)
        ((2, 4, 4), (2, 16, 4), (2, 8, 32))
    """

    def __init__(self, config: EDARConfig, metadata: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.config = config
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.encoder = _Encoder(config)
        if config.decoder_attention == "separate":
            # Two decoders: no shared attention between the action and visual targets.
            self.decoder = _Decoder(config, with_actions=True, with_visual=False)
            self.visual_decoder = (
                _Decoder(config, with_actions=False, with_visual=True) if config.predict_future else None
            )
        else:
            self.decoder = _Decoder(config)
            self.visual_decoder = None

    # -- checks ---------------------------------------------------------------
    @property
    def decode_actions_needs_context(self) -> bool:
        """True only when action queries may attend to visual positions (main-text mask)."""
        return self.decoder.has_visual and self.decoder.visual_from_context and self.config.decoder_mask == "main_text"

    @property
    def needs_context(self) -> bool:
        """Whether :meth:`forward` reads ``X_t`` at all."""
        return self.config.uses_context

    def _check_actions(self, actions: torch.Tensor) -> None:
        H, A = self.config.chunk_size, self.config.action_dim
        if actions.ndim != 3 or actions.shape[1:] != (H, A):
            raise ValueError(
                f"EDAR expects action chunks of shape (batch, {H}, {A}) (chunk_size={H}, action_dim={A} from its "
                f"config), got {tuple(actions.shape)}. Use a dataset/chunker with the same chunk size and action "
                f"dimension as the checkpoint, or train a new EDAR."
            )

    def _check_context(self, context: torch.Tensor | None, batch: int) -> None:
        N, D = self.config.num_context_tokens, self.config.context_dim
        if context is None:
            raise ValueError(
                f"This EDAR ({self.config.variant}) reads the current context tokens X_t of shape (batch, {N}, {D}), "
                f"but none were given. Append a VisualTokens (or StateTokens) transform before it."
            )
        if context.ndim != 3 or context.shape[0] != batch or context.shape[1:] != (N, D):
            raise ValueError(
                f"EDAR expects context tokens of shape ({batch}, {N}, {D}) (num_context_tokens={N}, context_dim={D} "
                f"from its config), got {tuple(context.shape)}. The image encoder, its token budget or the number of "
                f"views differs from the one this EDAR was trained with."
            )

    def _check_latent(self, z: torch.Tensor) -> None:
        K, d = self.config.num_latent_tokens, self.config.latent_dim
        if z.ndim != 3 or z.shape[1:] != (K, d):
            raise ValueError(f"EDAR latents must have shape (batch, {K}, {d}), got {tuple(z.shape)}.")

    # -- public API -----------------------------------------------------------
    def encode(self, actions: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """``Z_t = f_θ([A_t; R; X_t])``; ``context`` is ignored by variants without encoder context."""
        self._check_actions(actions)
        if self.config.encoder_context:
            self._check_context(context, actions.shape[0])
        else:
            context = None
        return self.encoder(actions, context)

    def decode(
        self,
        z: torch.Tensor,
        context: torch.Tensor | None = None,
        *,
        action_queries: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(Â_t, X̂_{t+H}) = g_φ(Z_t, V, X_t)``.

        Args:
            z: latent tokens ``(B, K, d_latent)``.
            context: current context tokens ``(B, N, D)``; needed when the decoder reads them.
            action_queries: override of the learned queries ``V`` (``(B, H, hidden)``),
                used by the mask tests; ``None`` in normal use.

        Returns:
            the reconstructed chunk ``(B, H, A)`` and the predicted future tokens
            ``(B, N, D)`` (``None`` for variants without future prediction).
        """
        self._check_latent(z)
        if self.decoder.visual_from_context or (
            self.visual_decoder is not None and self.visual_decoder.visual_from_context
        ):
            self._check_context(context, z.shape[0])
        actions, future = self.decoder(z, context, action_queries)
        if self.visual_decoder is not None:
            _, future = self.visual_decoder(z, context)
        return actions, future

    def decode_actions(
        self, z: torch.Tensor, context: torch.Tensor | None = None, *, num_actions: int | None = None
    ) -> torch.Tensor:
        """The action path only: ``Â_t`` ``(B, H, A)``, skipping the visual branch when the mask allows.

        Args:
            z: latent tokens ``(B, K, d_latent)``.
            context: current context tokens, read only under the main-text mask.
            num_actions: return only the first ``num_actions`` actions ``(B, num_actions, A)`` (what a
                chunk executor runs). Under the Appendix-A mask the action queries are causal, so
                those rows are computed from the first ``num_actions`` queries alone (the same values
                as the full chunk's first rows, at a fraction of the cost); otherwise the full chunk
                is decoded and sliced.
        """
        self._check_latent(z)
        H = self.config.chunk_size
        if num_actions is not None and not 1 <= num_actions <= H:
            raise ValueError(f"num_actions must be in [1, chunk_size={H}], got {num_actions}.")
        if not self.decode_actions_needs_context:
            causal = self.config.decoder_mask == "appendix_a"
            actions = self._decode_actions_only(z, num_actions if causal else None)
        else:
            self._check_context(context, z.shape[0])
            actions = self.decoder(z, context)[0]
        return actions if num_actions is None else actions[:, :num_actions]

    def _decode_actions_only(self, z: torch.Tensor, num_actions: int | None = None) -> torch.Tensor:
        # With the Appendix-A mask, latent and query rows never attend to visual
        # positions, and FFNs are position-wise, so dropping the visual tokens
        # gives exactly the same action outputs at a fraction of the cost; and
        # query i attends only to queries <= i, so the first num_actions queries
        # alone give the first num_actions actions.
        dec = self.decoder
        B = z.shape[0]
        h = dec.H if num_actions is None else num_actions
        y = torch.cat([dec.latent_in(z) + dec.latent_pos, dec.action_queries[:h].expand(B, -1, -1)], dim=1)
        n = dec.K + h
        mask = dec.mask[:n, :n]
        for block in dec.blocks:
            if isinstance(block, DualBranchBlock):
                y = y + block.attn(block.norm_attn(y), mask)
                y = y + block.ffn_act(block.norm_act(y))
            else:
                y = block(y, mask)
        return dec.action_out(dec.norm(y)[:, dec.K :])

    def forward(
        self, actions: torch.Tensor, context: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Encode then decode: returns ``(Z_t, Â_t, X̂_{t+H})``."""
        z = self.encode(actions, context)
        actions_hat, future_hat = self.decode(z, context)
        return z, actions_hat, future_hat

    # -- checkpoints ------------------------------------------------------------
    def save_pretrained(self, path: str, metadata: dict[str, Any] | None = None) -> None:
        """Write ``model.safetensors`` + ``config.json`` atomically into directory ``path``."""
        from edar_rl.checkpoint import save_checkpoint

        if metadata is not None:
            self.metadata.update(metadata)
        save_checkpoint(path, self.state_dict(), kind="edar", config=self.config.to_dict(), metadata=self.metadata)

    @classmethod
    def from_pretrained(cls, path: str, *, map_location: str | torch.device = "cpu") -> EDAR:
        """Load a checkpoint written by :meth:`save_pretrained`; refuses mismatched or damaged files."""
        from edar_rl.checkpoint import load_checkpoint

        ckpt = load_checkpoint(path, kind="edar", map_location=map_location)
        model = cls(EDARConfig.from_dict(ckpt.config), metadata=ckpt.metadata)
        ckpt.load_into(model)
        return model
