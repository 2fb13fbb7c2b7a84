"""Flow-matching loss for the downstream policy (stage 2), a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from edar_rl.keys import (
    ACTION_IS_PAD_KEY,
    INSTRUCTION_EMBEDDING_KEY,
    LATENT_KEY,
    STATE_KEY,
    VISUAL_TOKENS_KEY,
)
from edar_rl.policies.flow_matching import TIME_SAMPLINGS, TimeSampling, interpolate, sample_time, target_velocity
from edar_rl.policies.latent_flow import LatentFlowPolicy

__all__ = ["FlowMatchingLoss"]


class FlowMatchingLoss(LossModule):
    """Conditional flow-matching loss of the latent policy (paper, "Downstream Policy Evaluation").

    With ``Z_1`` the target (EDAR latents, action-only latents or a raw chunk) normalised
    by the policy's stored statistics, ``Z_0 ~ N(0, I)`` and ``tau ~ U[0, 1)``:

    .. math::

        Z_\\tau = (1 - \\tau) Z_0 + \\tau Z_1, \\qquad
        \\mathcal{L}_{\\mathrm{FM}} = \\mathbb{E}_{\\tau, Z_0, Z_1}
            \\big\\| v_\\psi(Z_\\tau, \\tau, \\mathbf{c}) - (Z_1 - Z_0) \\big\\|_2^2

    (EDAR paper, "Downstream Policy Evaluation", the :math:`\\mathcal{L}_{FM}` equation; the
    time convention is the one of :mod:`edar_rl.policies.flow_matching`). The squared norm is
    averaged over tokens and dims (``mean`` reduction); for a raw-chunk target the steps
    flagged by ``action_is_pad`` are excluded (the pad mask is used only when its shape
    matches the target's token dim and the key is present).

    Args:
        policy: the :class:`~edar_rl.policies.LatentFlowPolicy` to train.

    Keyword Args:
        reduction: ``"mean"`` (default) or ``"sum"`` over the valid elements.
        time_sampling: the law of ``tau``: ``"uniform"`` (default, the paper's) or ``"beta"`` (pi0's,
            weighted toward the noise end; :func:`~edar_rl.policies.flow_matching.sample_time`).

    Returns (from :meth:`forward`): a TensorDict with ``loss_flow`` (differentiable) and the
    detached diagnostics ``target_norm`` (RMS of the normalised target: ~1 when the
    statistics fit) and ``velocity_rms`` (RMS of the predicted velocity).

    Examples:
        >>> from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy
        >>> cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=4, token_dim=4, state_dim=3)
        >>> loss = FlowMatchingLoss(LatentFlowPolicy(cfg))
        >>> data = TensorDict({("edar", "latent"): torch.randn(8, 4, 4),
        ...                    ("observation", "state"): torch.randn(8, 3)}, batch_size=[8])
        >>> out = loss(data)
        >>> out["loss_flow"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss (re-key with :meth:`set_keys`).

        Attributes:
            target: the regression target ``Z_1``. Defaults to :data:`~edar_rl.keys.LATENT_KEY`
                (use :data:`~edar_rl.keys.ACTION_CHUNK_KEY` for the raw-chunk baseline).
            context: visual tokens. Defaults to :data:`~edar_rl.keys.VISUAL_TOKENS_KEY`.
            state: proprio state. Defaults to :data:`~edar_rl.keys.STATE_KEY`.
            instruction: instruction embedding. Defaults to :data:`~edar_rl.keys.INSTRUCTION_EMBEDDING_KEY`.
            pad_mask: padded chunk steps. Defaults to :data:`~edar_rl.keys.ACTION_IS_PAD_KEY`.
        """

        target: NestedKey = LATENT_KEY
        context: NestedKey = VISUAL_TOKENS_KEY
        state: NestedKey = STATE_KEY
        instruction: NestedKey = INSTRUCTION_EMBEDDING_KEY
        pad_mask: NestedKey = ACTION_IS_PAD_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_flow", "target_norm", "velocity_rms"]

    def __init__(self, policy: LatentFlowPolicy, *, reduction: str = "mean",
                 time_sampling: TimeSampling = "uniform") -> None:
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}.")
        if time_sampling not in TIME_SAMPLINGS:
            raise ValueError(f"time_sampling must be one of {TIME_SAMPLINGS}, got {time_sampling!r}.")
        super().__init__()
        self.policy = policy
        self.reduction = reduction
        self.time_sampling: TimeSampling = time_sampling

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        cfg = self.policy.backbone_config
        keys = [self.tensor_keys.target]
        if cfg.context_dim:
            keys.append(self.tensor_keys.context)
        if cfg.state_dim:
            keys.append(self.tensor_keys.state)
        if cfg.instruction_dim:
            keys.append(self.tensor_keys.instruction)
        return keys

    def _get(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"FlowMatchingLoss needs {key!r} but the batch has "
                f"{sorted(tensordict.keys(True, True), key=str)}; re-key the loss with set_keys(...)."
            )
        return value

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.policy.backbone_config
        target = self._get(tensordict, self.tensor_keys.target)
        shape = self.policy.target_shape
        if target.shape[-2:] != shape:
            raise ValueError(
                f"target {self.tensor_keys.target!r} has shape {tuple(target.shape)}, the policy "
                f"predicts {tuple(shape)} per sample."
            )
        batch = target.shape[:-2]
        n = batch.numel()
        cond = {}
        if cfg.context_dim:
            ctx = self._get(tensordict, self.tensor_keys.context)
            cond["context"] = ctx.reshape(n, *ctx.shape[-2:])
        if cfg.state_dim:
            cond["state"] = self._get(tensordict, self.tensor_keys.state).reshape(n, -1)
        if cfg.instruction_dim:
            cond["instruction"] = self._get(tensordict, self.tensor_keys.instruction).reshape(n, -1)

        z1 = self.policy.normalize_target(target.reshape(n, *shape))  # (n, T, d)
        z0 = torch.randn_like(z1)
        tau = sample_time(n, device=z1.device, dtype=z1.dtype, distribution=self.time_sampling)
        v = self.policy.velocity(interpolate(z0, z1, tau), tau, **cond)  # (n, T, d)
        err = (v - target_velocity(z0, z1)).pow(2)  # (n, T, d)

        weight = torch.ones_like(err)
        pad = tensordict.get(self.tensor_keys.pad_mask, None)
        if pad is not None and pad.shape[-1:] == shape[:1] and pad.shape[:-1] == batch:
            weight = weight * (~pad.reshape(n, shape[0], 1)).to(err.dtype)
        total = (err * weight).sum()
        loss = total / weight.sum().clamp_min(1.0) if self.reduction == "mean" else total
        return TensorDict(
            {
                "loss_flow": loss,
                "target_norm": z1.detach().pow(2).mean().sqrt(),
                "velocity_rms": v.detach().pow(2).mean().sqrt(),
            },
            batch_size=[],
        )
