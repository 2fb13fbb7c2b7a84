"""Fine-tuning batches that mix the agent's rollouts with the original demonstrations.

A batch is ``TensorDict({"rollout": <n_r transitions>, "demo": <n_d demo chunks>}, [])``
(either part may be missing). :class:`MixedFinetuneLoss` applies a rollout loss
(:class:`~edar_rl.objectives.flow_matching.FlowMatchingLoss` for success-filtered
self-imitation, :class:`~edar_rl.finetune.awr.AdvantageWeightedFlowLoss` for the RL
option) to the first part and the demonstrations' flow-matching loss to the second, and
weights the two by their sample counts, so ``demo_fraction`` *is* the share of the
gradient that comes from demonstrations:

.. math::

    \\mathcal{L} = \\frac{n_r}{n_r + n_d} \\mathcal{L}_{\\text{rollout}}
                 + \\frac{n_d}{n_r + n_d} \\mathcal{L}_{\\text{FM}}^{\\text{demo}}
                 \\; (+ \\mathcal{L}_V \\text{ unweighted, for the RL option})

Both parts are regressed onto targets in the policy's own units: the executed latents
``Z_t`` a rollout stored (the actor's output, in data units) and the EDAR encodings of
the demonstration chunks, both normalised inside the loss with the policy's fixed target
statistics (:meth:`~edar_rl.policies.LatentFlowPolicy.normalize_target`).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.objectives.common import LossModule

__all__ = ["ROLLOUT_BATCH_KEY", "DEMO_BATCH_KEY", "split_batch_size", "sampling_buffer", "MixedFinetuneLoss"]

#: Sub-batch of rollout transitions in a mixed batch.
ROLLOUT_BATCH_KEY = "rollout"
#: Sub-batch of demonstration chunks in a mixed batch.
DEMO_BATCH_KEY = "demo"
#: Rollout-loss entries that are not scaled by the rollout share (the critic trains on all of it).
_UNSCALED = ("loss_critic",)


def split_batch_size(batch_size: int, demo_fraction: float, *, rollouts_available: bool = True) -> tuple[int, int]:
    """``(n_rollout, n_demo)`` of a batch; all demos when there is no rollout to draw.

    Raises:
        ValueError: ``demo_fraction`` outside ``[0, 1]`` or ``batch_size < 1``.
    """
    if not 0.0 <= demo_fraction <= 1.0:
        raise ValueError(f"demo_fraction must be in [0, 1], got {demo_fraction}.")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}.")
    if not rollouts_available:
        return 0, batch_size
    n_demo = int(math.floor(batch_size * demo_fraction + 0.5))
    return batch_size - n_demo, n_demo


def sampling_buffer(data: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictReplayBuffer:
    """A uniform replay buffer over ``data`` (e.g. the success-filtered transitions), drawing with ``generator``.

    Args:
        data: transitions, batch size ``[N]``, ``N >= 1``.
        generator: the random generator of ``sample`` (its state makes a run resumable).
    """
    if data.batch_size.numel() == 0:
        raise ValueError("sampling_buffer needs at least one transition; the data is empty.")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.batch_size.numel()), sampler=RandomSampler())
    rb.extend(data.reshape(-1))
    if generator is not None:
        rb.set_rng(generator)
    return rb


class MixedFinetuneLoss(LossModule):
    """A rollout loss and the demonstrations' flow-matching loss, weighted by sample counts.

    Args:
        rollout_loss: loss of the ``"rollout"`` sub-batch (returns ``loss_*`` entries).
        demo_loss: loss of the ``"demo"`` sub-batch (``None``: rollouts only).

    Keyword Args:
        rollout_key, demo_key: names of the two sub-batches.

    Returns (from :meth:`forward`): ``loss_rollout_<name>`` (scaled by ``n_r / n``; a
    ``loss_critic`` is passed through unscaled), ``loss_demo`` (scaled by ``n_d / n``),
    the detached ``rollout_fraction`` and the rollout loss's other entries prefixed
    ``rollout_``.

    Examples:
        >>> from edar_rl.objectives.flow_matching import FlowMatchingLoss
        >>> from edar_rl.policies import FlowBackboneConfig, LatentFlowPolicy
        >>> cfg = FlowBackboneConfig.from_preset("cpu_tiny", num_tokens=2, token_dim=3, state_dim=2)
        >>> policy = LatentFlowPolicy(cfg)
        >>> part = lambda n: TensorDict({("edar", "latent"): torch.randn(n, 2, 3),
        ...                              ("observation", "state"): torch.randn(n, 2)}, [n])
        >>> loss = MixedFinetuneLoss(FlowMatchingLoss(policy), FlowMatchingLoss(policy))
        >>> out = loss(TensorDict({"rollout": part(3), "demo": part(1)}, []))
        >>> float(out["rollout_fraction"])
        0.75
    """

    def __init__(
        self,
        rollout_loss: LossModule,
        demo_loss: LossModule | None,
        *,
        rollout_key: NestedKey = ROLLOUT_BATCH_KEY,
        demo_key: NestedKey = DEMO_BATCH_KEY,
    ) -> None:
        super().__init__()
        self.rollout_loss = rollout_loss
        self.demo_loss = demo_loss
        self.rollout_key, self.demo_key = rollout_key, demo_key

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        roll = tensordict.get(self.rollout_key, None)
        demo = tensordict.get(self.demo_key, None) if self.demo_loss is not None else None
        n_r = 0 if roll is None else roll.batch_size.numel()
        n_d = 0 if demo is None else demo.batch_size.numel()
        if n_r + n_d == 0:
            raise ValueError(
                f"MixedFinetuneLoss got no samples: the batch has {sorted(tensordict.keys(), key=str)}, "
                f"expected {self.rollout_key!r} and/or {self.demo_key!r} sub-batches."
            )
        share_r, share_d = n_r / (n_r + n_d), n_d / (n_r + n_d)
        out: dict[str, torch.Tensor] = {"rollout_fraction": torch.tensor(share_r)}
        if n_r:
            for key, value in self.rollout_loss(roll).items():
                if key in _UNSCALED:
                    out[key] = value
                elif key.startswith("loss_"):
                    out[f"loss_rollout_{key[len('loss_'):]}"] = share_r * value
                else:
                    out[f"rollout_{key}"] = value.detach()
        if n_d:
            demo_out = self.demo_loss(demo)
            out["loss_demo"] = share_d * sum(v for k, v in demo_out.items() if k.startswith("loss_"))
        return TensorDict(out, batch_size=[])
