r"""The policy backbone: a compact transformer velocity field ``v_psi(Z_tau, tau, c)``.

One network serves every action interface of the paper's controlled comparison
(EDAR latents ``[K, d_latent]``, raw chunks ``[H, A]``, the action-only
baseline's latents): the interface is only ``(num_tokens, token_dim)``. The
paper plugs EDAR into SmolVLA / pi0 / FLOWER; this backbone is our CPU-sized
stand-in with the same conditioning (visual tokens, proprio state, language
instruction) so a larger backbone can be dropped in behind the same signature.

Token sequence (RMSNorm pre-norm blocks shared with EDAR, :mod:`edar_rl.modules.blocks`)::

    [ Pi_x(X_t) (N tokens) | Pi_s(state) | Pi_e(instruction) | time | Pi_a(Z_tau) (T tokens) ]
      \_____________________ condition prefix _____________/   \____ per-step suffix ____/

**Attention layout** (:attr:`FlowBackboneConfig.attention`):

- ``"prefix"`` (default): the condition tokens attend only to each other; the time and action
  tokens attend to everything. This is the block-causal layout of pi0 (image and language tokens
  never attend to the state/action block) and of SmolVLA (the VLM prefix is computed without the
  action expert), the backbones the paper plugs EDAR into. The prefix then does not depend on
  ``(Z_tau, tau)``, so :meth:`FlowTransformer.encode_condition` computes its per-layer keys and
  values once per observation and each Euler step recomputes only the ``1 + T`` suffix tokens,
  exactly (up to float summation order) what the masked full sequence computes.
- ``"full"``: bidirectional attention over the whole sequence, so the condition tokens also read
  the noisy actions and the time, and every Euler step re-runs the backbone over the condition
  tokens. This was the only layout before the prefix cache existed; checkpoints saved without an
  ``attention`` field are this layout and load as such
  (:meth:`FlowBackboneConfig.from_dict`), with unchanged outputs.

**Conditioning of the action tokens** (:attr:`FlowBackboneConfig.conditioning`):

- ``"tokens"`` (the layout above alone): the action tokens see the observation only through
  attention to the condition prefix.
- ``"adaln"``: also an adaLN modulation of the time and action tokens, as DiT conditions its
  tokens on the class and time and pi0.5's action expert on the time: every block's two RMSNorms
  get a per-sample shift, scale and gate from ``c = time + Pool(observation)``, where ``Pool`` is
  an MLP over the concatenated raw conditions (flattened visual tokens, state, instruction: the
  input of the MLP peer, :class:`~edar_rl.policies.mlp.MLPChunkPolicy`), and the output norm a
  shift and scale. ``Pool`` is two layers as wide as the backbone by default; ``pool_hidden_dim`` /
  ``pool_layers`` widen and deepen it (``pool_hidden_dim=256, pool_layers=4`` is the MLP peer's trunk
  of three 256-wide hidden layers), an option for conditions wider than the backbone (image tokens:
  ``N * D`` in the hundreds). The modulation layers start at zero, so the untrained field is the
  ``"tokens"`` one (gates enter as ``1 + g``, not DiT's zero gates: the block starts as a plain
  block, not as the identity). The condition prefix is not modulated, so the prefix cache holds.
  Checkpoints saved before the option existed are ``"tokens"``.

Every condition is optional (dimension 0 disables it), so the same class is also
an unconditional flow for tests.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal, NamedTuple

import torch
from torch import nn

from edar_rl.modules.blocks import KeyValue, TransformerBlock

__all__ = ["AttentionLayout", "Conditioning", "ConditionCache", "FlowBackboneConfig", "FlowTransformer", "timestep_embedding"]

PresetName = Literal["paper", "cpu_small", "cpu_tiny"]
AttentionLayout = Literal["prefix", "full"]
_LAYOUTS = ("prefix", "full")
Conditioning = Literal["tokens", "adaln"]
_CONDITIONINGS = ("tokens", "adaln")

_PRESETS: dict[str, dict[str, int]] = {
    # The paper's policies are SmolVLA / FLOWER (hundreds of M parameters); "paper"
    # here is the width of EDAR itself (8 layers x 512, 8 heads, FFN 4x), a GPU config.
    "paper": {"hidden_dim": 512, "depth": 8, "num_heads": 8, "ffn_ratio": 4},
    "cpu_small": {"hidden_dim": 128, "depth": 4, "num_heads": 4, "ffn_ratio": 4},
    "cpu_tiny": {"hidden_dim": 32, "depth": 2, "num_heads": 2, "ffn_ratio": 2},
}


@dataclass(frozen=True)
class FlowBackboneConfig:
    """Sizes of :class:`FlowTransformer`.

    Args:
        num_tokens: ``T``, action tokens predicted (``K`` latents or ``H`` chunk steps).
        token_dim: per-token width (``d_latent`` or ``A``).
        context_dim: ``D`` of the visual tokens, 0 for no visual condition.
        num_context_tokens: ``N``, number of visual tokens (fixed, positions are learned).
        state_dim: proprio state width ``S``, 0 for none.
        instruction_dim: instruction embedding width ``E``, 0 for none.
        hidden_dim: transformer width.
        depth: number of transformer blocks.
        num_heads: attention heads.
        ffn_ratio: feed-forward expansion.
        attention: ``"prefix"`` (condition tokens attend only to conditions: cached across Euler
            steps, the pi0 / SmolVLA layout) or ``"full"`` (bidirectional over conditions, time and
            actions: the layout of checkpoints saved before this option existed). See the module
            docstring.
        conditioning: ``"tokens"`` (attention to the condition prefix only) or ``"adaln"`` (plus an
            adaLN modulation of the time and action tokens by ``time + Pool(observation)``; needs
            ``attention="prefix"``). See the module docstring.
        pool_hidden_dim: hidden width of ``Pool`` (``"adaln"``); 0 (default) is ``hidden_dim``.
        pool_layers: linear layers of ``Pool`` (SiLU between them), >= 2; the last maps to ``hidden_dim``.
            The defaults ``(0, 2)`` are the layout of checkpoints saved before these fields existed.
    """

    num_tokens: int
    token_dim: int
    context_dim: int = 0
    num_context_tokens: int = 0
    state_dim: int = 0
    instruction_dim: int = 0
    hidden_dim: int = 128
    depth: int = 4
    num_heads: int = 4
    ffn_ratio: int = 4
    attention: AttentionLayout = "prefix"
    conditioning: Conditioning = "tokens"
    pool_hidden_dim: int = 0
    pool_layers: int = 2

    def __post_init__(self) -> None:
        if self.attention not in _LAYOUTS:
            raise ValueError(f"attention must be one of {_LAYOUTS}, got {self.attention!r}.")
        if self.conditioning not in _CONDITIONINGS:
            raise ValueError(f"conditioning must be one of {_CONDITIONINGS}, got {self.conditioning!r}.")
        if self.conditioning == "adaln" and self.attention != "prefix":
            # with "full" the condition tokens share the sequence with the modulated suffix
            raise ValueError("conditioning='adaln' modulates the suffix of the 'prefix' layout; "
                             "use attention='prefix' with it.")
        if self.pool_hidden_dim < 0 or self.pool_layers < 2:
            raise ValueError(f"pool_hidden_dim must be >= 0 (0: hidden_dim) and pool_layers >= 2, got "
                             f"{self.pool_hidden_dim} and {self.pool_layers}.")
        if (self.pool_hidden_dim or self.pool_layers != 2) and self.conditioning != "adaln":
            raise ValueError("pool_hidden_dim / pool_layers size the adaLN pool; set conditioning='adaln' "
                             "or leave them at 0 / 2.")
        if self.num_tokens < 1 or self.token_dim < 1:
            raise ValueError(
                f"num_tokens and token_dim must be >= 1, got {self.num_tokens} and {self.token_dim}."
            )
        if (self.context_dim > 0) != (self.num_context_tokens > 0):
            raise ValueError(
                "context_dim and num_context_tokens must both be > 0 (visual condition) or both 0 "
                f"(none), got context_dim={self.context_dim}, num_context_tokens={self.num_context_tokens}."
            )

    @classmethod
    def from_preset(cls, name: PresetName, **fields: Any) -> FlowBackboneConfig:
        """Builds a config from a named size preset, then applies ``fields``.

        Args:
            name: ``"paper"``, ``"cpu_small"`` or ``"cpu_tiny"``.
            **fields: the interface sizes (``num_tokens``, ``token_dim``, condition dims) and any override.

        Examples:
            >>> cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=4)
            >>> cfg.hidden_dim
            32
        """
        if name not in _PRESETS:
            raise ValueError(f"Unknown preset {name!r}; choose one of {sorted(_PRESETS)}.")
        return cls(**{**_PRESETS[name], **fields})

    def replace(self, **fields: Any) -> FlowBackboneConfig:
        """Returns a copy with ``fields`` changed."""
        return replace(self, **fields)

    @property
    def pooled_dim(self) -> int:
        """Width of the concatenated raw conditions ``Pool`` reads (``"adaln"``)."""
        return self.num_context_tokens * self.context_dim + self.state_dim + self.instruction_dim

    def to_dict(self) -> dict[str, int | str]:
        """JSON-serialisable fields."""
        return asdict(self)

    @classmethod
    def from_dict(cls, fields: dict[str, Any]) -> FlowBackboneConfig:
        """Inverse of :meth:`to_dict`; a dict without ``attention`` (saved before the option existed) is ``"full"``,
        one without ``conditioning`` is ``"tokens"``.

        Args:
            fields: a :meth:`to_dict` result, e.g. from a checkpoint's ``config.json``.
        """
        return cls(**{"attention": "full", **fields})


class ConditionCache(NamedTuple):
    """What :meth:`FlowTransformer.encode_condition` computes once per observation.

    Attributes:
        prefix: the embedded condition tokens ``(B, P, d)`` (``"full"`` layout, re-attended every step),
            or ``None``.
        kv: per block, the condition prefix's keys and values, each ``(B, heads, P, d / heads)``
            (``"prefix"`` layout), or ``()``.
        pooled: ``Pool(observation)`` ``(B, d)`` (``"adaln"`` conditioning), or ``None``.
    """

    prefix: torch.Tensor | None
    kv: tuple[KeyValue, ...]
    pooled: torch.Tensor | None = None


def timestep_embedding(tau: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding of ``tau`` in ``[0, 1]`` (scaled by 1000 as in DDPM/DiT).

    Shape:
        - tau: ``(B,)`` -> ``(B, dim)``
    """
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, device=tau.device, dtype=torch.float32) / half
    )
    args = 1000.0 * tau.float()[:, None] * freqs[None]  # (B, half)
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb.to(tau.dtype)


def _pool_mlp(n_in: int, hidden: int, n_out: int, layers: int) -> nn.Sequential:
    # Linear, SiLU, ..., Linear: the (0, 2) default builds the same modules (and state-dict keys) as before.
    widths = [n_in, *[hidden] * (layers - 1), n_out]
    modules: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        modules += [nn.Linear(a, b)] + ([nn.SiLU()] if i < layers - 1 else [])
    return nn.Sequential(*modules)


class FlowTransformer(nn.Module):
    """Velocity field ``v_psi(Z_tau, tau, c)`` over action tokens.

    Args:
        config: the sizes.

    The field is split in two so that sampling can reuse the conditioning:
    :meth:`encode_condition` (depends on the observation only) and :meth:`velocity_from`
    (the per-Euler-step part); :meth:`forward` is the two in sequence.

    Shape:
        - z_tau: ``(B, T, token_dim)``
        - tau: ``(B,)`` in ``[0, 1]``
        - context: ``(B, N, context_dim)`` or ``None`` when ``context_dim == 0``
        - state: ``(B, state_dim)`` or ``None``
        - instruction: ``(B, instruction_dim)`` or ``None``
        - output: ``(B, T, token_dim)``

    Examples:
        >>> cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=3, state_dim=5)
        >>> net = FlowTransformer(cfg)
        >>> net(torch.zeros(2, 4, 3), torch.rand(2), state=torch.zeros(2, 5)).shape
        torch.Size([2, 4, 3])
    """

    def __init__(self, config: FlowBackboneConfig) -> None:
        super().__init__()
        self.config = config
        d = config.hidden_dim
        self.action_in = nn.Linear(config.token_dim, d)
        self.action_pos = nn.Parameter(torch.zeros(1, config.num_tokens, d))
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.context_in = nn.Linear(config.context_dim, d) if config.context_dim else None
        self.context_pos = (
            nn.Parameter(torch.zeros(1, config.num_context_tokens, d)) if config.context_dim else None
        )
        self.state_in = nn.Linear(config.state_dim, d) if config.state_dim else None
        self.instruction_in = nn.Linear(config.instruction_dim, d) if config.instruction_dim else None
        self.blocks = nn.ModuleList(
            TransformerBlock(d, config.num_heads, config.ffn_ratio) for _ in range(config.depth)
        )
        self.norm_out = nn.RMSNorm(d)
        self.head = nn.Linear(d, config.token_dim)
        self.pool = self.modulation = self.out_modulation = None
        if config.conditioning == "adaln":
            if config.pooled_dim:
                self.pool = _pool_mlp(config.pooled_dim, config.pool_hidden_dim or d, d, config.pool_layers)
            # per block: shift, scale, gate of attention and FFN; the output norm: shift, scale
            self.modulation = nn.ModuleList(nn.Linear(d, 6 * d) for _ in range(config.depth))
            self.out_modulation = nn.Linear(d, 2 * d)
            for layer in (*self.modulation, self.out_modulation):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
        nn.init.normal_(self.action_pos, std=0.02)
        if self.context_pos is not None:
            nn.init.normal_(self.context_pos, std=0.02)
        # Zero-initialised head: the untrained field is v = 0, so sampling returns z0
        # (a standard flow/DiT choice that keeps early training stable).
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def _check(self, name: str, value: torch.Tensor | None, dim: int) -> None:
        if dim and value is None:
            raise ValueError(f"FlowTransformer was built with {name}_dim={dim} but got {name}=None.")
        if not dim and value is not None:
            raise ValueError(
                f"FlowTransformer was built without a {name} condition ({name}_dim=0) but got a {name} "
                "tensor; rebuild the config with its dimension."
            )

    def _condition_tokens(
        self, context: torch.Tensor | None, state: torch.Tensor | None, instruction: torch.Tensor | None
    ) -> torch.Tensor | None:
        cfg = self.config
        self._check("context", context, cfg.context_dim)
        self._check("state", state, cfg.state_dim)
        self._check("instruction", instruction, cfg.instruction_dim)
        tokens = []
        if self.context_in is not None:
            tokens.append(self.context_in(context) + self.context_pos)  # (B, N, d)
        if self.state_in is not None:
            tokens.append(self.state_in(state)[:, None])  # (B, 1, d)
        if self.instruction_in is not None:
            tokens.append(self.instruction_in(instruction)[:, None])  # (B, 1, d)
        return torch.cat(tokens, dim=1) if tokens else None  # (B, P, d)

    def encode_condition(
        self,
        context: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        instruction: torch.Tensor | None = None,
    ) -> ConditionCache:
        """The part of the field that does not depend on ``(Z_tau, tau)``: computed once per observation.

        Shape:
            - context: ``(B, N, context_dim)``; state: ``(B, state_dim)``; instruction: ``(B, instruction_dim)``
              (those the config has; ``None`` otherwise)

        Returns:
            A :class:`ConditionCache` for :meth:`velocity_from`.
        """
        prefix = self._condition_tokens(context, state, instruction)
        pooled = None
        if self.pool is not None:
            flat = [c.flatten(1) for c in (context, state, instruction) if c is not None]
            pooled = self.pool(torch.cat(flat, dim=-1))  # (B, d)
        if self.config.attention == "full" or prefix is None:
            return ConditionCache(prefix, (), pooled)
        kv = []
        x = prefix  # (B, P, d)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            if i == last:  # the prefix's own output after the last block is never read
                kv.append(block.key_value(x))
            else:
                x, layer_kv = block.forward_with_kv(x)
                kv.append(layer_kv)
        return ConditionCache(None, tuple(kv), pooled)

    def velocity_from(self, condition: ConditionCache, z_tau: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """The field at ``(Z_tau, tau)`` given the observation's :meth:`encode_condition`.

        Shape:
            - z_tau: ``(B, T, token_dim)``; tau: ``(B,)`` -> ``(B, T, token_dim)``
        """
        cfg = self.config
        time = self.time_mlp(timestep_embedding(tau, cfg.hidden_dim))  # (B, d)
        # The time embedding is also added to every action token: a single time token
        # alone makes the field's tau-dependence pass through attention only.
        actions = self.action_in(z_tau) + self.action_pos + time[:, None]  # (B, T, d)
        suffix = [time[:, None], actions]  # (B, 1, d), (B, T, d)
        mods: list[torch.Tensor | None] = [None] * len(self.blocks)
        out_shift = out_scale = None
        if self.modulation is not None:
            c = nn.functional.silu(time if condition.pooled is None else time + condition.pooled)  # (B, d)
            mods = [m(c).unflatten(-1, (6, -1)) for m in self.modulation]  # each (B, 6, d)
            out_shift, out_scale = self.out_modulation(c)[:, None].chunk(2, dim=-1)  # (B, 1, d) each
        if condition.kv:
            x = torch.cat(suffix, dim=1)  # (B, 1 + T, d)
            for block, kv, mod in zip(self.blocks, condition.kv, mods, strict=True):
                x = block(x, past_kv=kv, modulation=mod)  # the suffix attends to the cached prefix and itself
        else:
            prefix = [] if condition.prefix is None else [condition.prefix]
            x = torch.cat([*prefix, *suffix], dim=1)  # (B, L, d)
            for block, mod in zip(self.blocks, mods, strict=True):
                x = block(x, modulation=mod)  # modulated only without a prefix ("adaln" needs "prefix")
        h = self.norm_out(x[:, -cfg.num_tokens :])  # (B, T, d)
        if out_scale is not None:
            h = h * (1 + out_scale) + out_shift
        return self.head(h)  # (B, T, token_dim)

    def forward(
        self,
        z_tau: torch.Tensor,
        tau: torch.Tensor,
        context: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        instruction: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.velocity_from(self.encode_condition(context, state, instruction), z_tau, tau)
