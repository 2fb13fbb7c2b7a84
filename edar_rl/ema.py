"""An exponential moving average of a policy's weights, the copy that is evaluated and saved.

Diffusion Policy (Chi et al., 2023) and openpi's ``TrainConfig.ema_decay`` evaluate an EMA of the
weights rather than the last iterate: a flow/diffusion loss is a noisy per-step estimate (a random
time and a random ``Z_0`` per sample), so the last iterate carries the last few hundred steps'
noise. The paper does not say it uses one; here it is an option of stage 2 and of the MLP peer
(``policy_optim.ema_decay``), off by default. Measured (``benchmarks/RESULTS.md`` §7f, images, 10 000 steps):
under stage 2's cosine schedule the average lies within 0.8% of the last iterate and scores like it.

The average is :class:`torch.optim.swa_utils.AveragedModel` (a copy of the model whose parameters
and buffers are updated after each optimiser step) with Diffusion Policy's warm-up of the decay:
``decay_t = min(ema_decay, 1 - (1 + t) ** -0.75)`` at update ``t`` (0.0 at the first update, 0.994
after 1 000, 0.999 after 10 000), so a short run is not stuck near its random initialisation.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

__all__ = ["EMA_WARMUP_POWER", "ema_decay_at", "make_ema"]

#: Diffusion Policy's ``EMAModel(power=0.75)``: the decay's warm-up exponent.
EMA_WARMUP_POWER = 0.75


def ema_decay_at(update: int, max_decay: float) -> float:
    """The decay applied at the ``update``-th average (0-based): ``min(max_decay, 1 - (1 + update) ** -0.75)``."""
    return float(_decay(torch.tensor(int(update)), float(max_decay)))


def _decay(num_averaged: torch.Tensor, max_decay: float) -> torch.Tensor:
    # on the counter's device, in float64: reading the counter back to the host would wait for the GPU every step
    return (1.0 - (1.0 + num_averaged.double()) ** -EMA_WARMUP_POWER).clamp(max=max_decay)


def make_ema(model: nn.Module, decay: float) -> AveragedModel:
    """An :class:`~torch.optim.swa_utils.AveragedModel` of ``model`` (parameters and buffers) with the warm-up.

    Call ``ema.update_parameters(model)`` after each optimiser step; ``ema.module`` is the averaged copy,
    ``ema.max_decay`` the cap.

    Raises:
        ValueError: ``decay`` outside ``(0, 1)``.
    """
    if not 0.0 < float(decay) < 1.0:
        raise ValueError(f"ema_decay must be in (0, 1), e.g. 0.9999 (Diffusion Policy's), got {decay}; "
                         f"leave it unset (null) for no average.")
    max_decay = float(decay)

    @torch.no_grad()
    def average(averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged: torch.Tensor) -> None:
        # AveragedModel copies the weights at its first update and calls this from the second on:
        # num_averaged is then 1, 2, ... (the number of updates so far)
        # (AveragedModel groups the tensors by dtype: a group of integer buffers is copied, not averaged)
        if not averaged[0].is_floating_point():
            torch._foreach_copy_(averaged, current)
            return
        weight = (1.0 - _decay(num_averaged, max_decay)).to(averaged[0].dtype)
        torch._foreach_lerp_(averaged, current, weight)

    ema = AveragedModel(model, multi_avg_fn=average, use_buffers=True)
    ema.max_decay = max_decay  # the cap travels with the average: a resume with another one is refused
    return ema
