"""Stage-1 objective: action reconstruction plus visual-consequence prediction.

Paper: EDAR, Method, Eqs. for :math:`\\mathcal{L}_{act}`, :math:`\\mathcal{L}_{eff}`
and :math:`\\mathcal{L}_{EDAR}`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from edar_rl import keys as K
from edar_rl.modules.edar import EDAR
from edar_rl.modules.wrappers import get_entry

__all__ = ["EDARLoss", "masked_action_mse", "effect_cosine_loss", "make_edar_optimizer"]

#: λ per benchmark from the paper's Appendix table "Training recipes".
PAPER_LAMBDA = {"libero": 0.2, "calvin": 0.1, "metaworld": 0.2, "real_world": 0.2}


def masked_action_mse(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor | None) -> torch.Tensor:
    """Mean squared error over the valid chunk steps.

    Averaged over valid (step, action-dim) entries, i.e. ``F.mse_loss`` restricted
    to steps with ``is_pad == False`` (the paper's :math:`\\frac1H\\sum_h\\|\\cdot\\|^2`
    up to the constant factor ``A``, which λ absorbs).

    Shape:
        - pred, target: ``(B, H, A)``; is_pad: ``(B, H)`` bool or ``None``
    """
    err = (pred - target).pow(2)  # (B, H, A)
    if is_pad is None:
        return err.mean()
    valid = (~is_pad).unsqueeze(-1).to(err.dtype)  # (B, H, 1)
    # clamp: a batch made only of padding must not divide by zero.
    return (err * valid).sum() / (valid.sum() * err.shape[-1]).clamp_min(1.0)


def effect_cosine_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """:math:`1 - \\cos(\\mathrm{sg}(X_{t+H}), \\hat X_{t+H})` per token, averaged over tokens.

    Per patch token, averaged over the patches of each view and over views —
    the "feature field" reading of the paper's per-view cosine (the decoder
    predicts a feature per patch, so each patch is compared on its own). All
    views carry the same number of tokens, so the mean over all ``N = M·P``
    tokens equals the mean over views of per-view means. The target is
    detached here (stop-gradient), whatever the caller passes.

    Shape:
        - pred, target: ``(B, N, D)``
    """
    return (1.0 - F.cosine_similarity(pred, target.detach(), dim=-1, eps=1e-6)).mean()


class EDARLoss(LossModule):
    """EDAR's representation-learning loss.

    .. math::

        \\mathcal{L}_{EDAR} = \\mathcal{L}_{act} + \\lambda\\,\\mathcal{L}_{eff},\\quad
        \\mathcal{L}_{act} = \\mathrm{MSE}_{valid}(A_t, \\hat A_t),\\quad
        \\mathcal{L}_{eff} = 1 - \\cos(\\mathrm{sg}(X_{t+H}), \\hat X_{t+H})

    Returns a TensorDict whose ``loss_*`` entries sum to the objective
    (``loss_act``, and ``loss_eff`` already multiplied by λ when the model predicts
    the future) and detached diagnostics (``act_mse``, ``eff_cosine_distance``,
    ``latent_std``).

    Args:
        edar: the model being trained.
        effect_weight: λ (paper: 0.2 LIBERO, 0.2 Meta-World, 0.1 CALVIN).
        latent_noise: departure from the paper, off (``0``) by default: the decoder reads
            ``Z + latent_noise * std(Z) * ε`` (``ε ~ N(0, I)``, ``std`` per latent coordinate over
            the batch, detached) instead of ``Z``, so that it learns to decode the latent errors a
            stage-2 policy makes (which are of that relative size in the policy's normalised
            units). Relative to the latent's own spread so that the encoder cannot escape it by
            scaling the latent up. The stage-2 targets are always the clean ``Z``.

    Examples:
        >>> from edar_rl.modules import EDAR, EDARConfig
        >>> edar = EDAR(EDARConfig.from_preset("cpu_tiny", action_dim=2, chunk_size=4,
        ...                                    context_dim=8, num_context_tokens=3))
        >>> loss = EDARLoss(edar, effect_weight=0.2)
        >>> td = TensorDict({("vla_action", "chunk"): torch.randn(5, 4, 2),
        ...                  "action_is_pad": torch.zeros(5, 4, dtype=torch.bool),
        ...                  ("edar", "visual_tokens"): torch.randn(5, 3, 8),
        ...                  ("edar", "future_visual_tokens"): torch.randn(5, 3, 8)}, [5])
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_act', 'loss_eff']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable TensorDict keys (re-key with :meth:`set_keys`).

        Attributes:
            action_chunk: normalised target chunk ``[*B, H, A]``.
            action_is_pad: padding mask ``[*B, H]``.
            context: current context tokens ``X_t``.
            future_context: target tokens ``X_{t+H}``.
        """

        action_chunk: NestedKey = K.ACTION_CHUNK_KEY
        action_is_pad: NestedKey = K.ACTION_IS_PAD_KEY
        context: NestedKey = K.VISUAL_TOKENS_KEY
        future_context: NestedKey = K.FUTURE_VISUAL_TOKENS_KEY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, edar: EDAR, *, effect_weight: float = 0.2, latent_noise: float = 0.0) -> None:
        if latent_noise < 0:
            raise ValueError(f"latent_noise must be >= 0 (a std relative to the latent's), got {latent_noise}.")
        super().__init__()
        self.edar = edar
        self.effect_weight = float(effect_weight)
        self.latent_noise = float(latent_noise)

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [self.tensor_keys.action_chunk, self.tensor_keys.action_is_pad]
        if self.edar.needs_context:
            keys.append(self.tensor_keys.context)
        if self.edar.config.predict_future:
            keys.append(self.tensor_keys.future_context)
        return keys

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_act", "act_mse", "latent_std"]
        if self.edar.config.predict_future:
            keys += ["loss_eff", "eff_cosine_distance"]
        return keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        owner = type(self).__name__
        chunk = get_entry(tensordict, self.tensor_keys.action_chunk, owner)
        is_pad = tensordict.get(self.tensor_keys.action_is_pad, default=None)
        context = get_entry(tensordict, self.tensor_keys.context, owner) if self.edar.needs_context else None
        chunk = chunk.reshape(-1, *chunk.shape[-2:])
        if is_pad is not None:
            is_pad = is_pad.reshape(-1, is_pad.shape[-1])
        if context is not None:
            context = context.reshape(-1, *context.shape[-2:])

        z = self.edar.encode(chunk, context)
        z_dec = z
        if self.latent_noise > 0:
            # per (token, dim) spread over the batch, detached: noise relative to the latent's scale
            spread = z.detach().std(0, keepdim=True, correction=0)  # (1, K, d)
            z_dec = z + self.latent_noise * spread * torch.randn_like(z)
        a_hat, x_hat = self.edar.decode(z_dec, context)
        loss_act = masked_action_mse(a_hat, chunk, is_pad)
        out = {
            "loss_act": loss_act,
            "act_mse": loss_act.detach(),
            "latent_std": z.detach().std(),
        }
        if x_hat is not None:
            target = get_entry(tensordict, self.tensor_keys.future_context, owner)
            target = target.reshape(-1, *target.shape[-2:])
            if target.shape != x_hat.shape:
                raise ValueError(
                    f"Future context tokens have shape {tuple(target.shape)} but EDAR predicts {tuple(x_hat.shape)}; "
                    f"X_t and X_(t+H) must come from the same encoder and token budget."
                )
            eff = effect_cosine_loss(x_hat, target)
            out["loss_eff"] = self.effect_weight * eff
            out["eff_cosine_distance"] = eff.detach()
        return TensorDict(out, batch_size=[])


def make_edar_optimizer(
    model: torch.nn.Module,
    *,
    total_steps: int,
    lr: float = 1e-4,
    final_lr: float = 1e-5,
    betas: tuple[float, float] = (0.9, 0.99),
    weight_decay: float = 0.0,
    fused: bool = True,
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """The paper's stage-1 recipe: Adam, betas (0.9, 0.99), learning rate ``lr -> final_lr``.

    The paper gives the end points (1e-4 -> 1e-5) but not the curve; we use a
    cosine decay over ``total_steps``.

    ``fused`` selects PyTorch's fused Adam kernel (CPU and CUDA): the same update in one
    pass over the parameters, 3x faster than the per-tensor loop on the paper preset
    (102 vs 316 ms per step, one thread); it differs from the loop in the last bit
    (6e-8 after 50 steps). ``fused=False`` is the loop.
    """
    if total_steps <= 0:
        raise ValueError(f"total_steps must be positive, got {total_steps}.")
    optim = torch.optim.Adam(model.parameters(), lr=lr, betas=betas, weight_decay=weight_decay, fused=fused or None)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=total_steps, eta_min=final_lr)
    return optim, sched
