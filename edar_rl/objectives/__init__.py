"""Losses (TorchRL ``LossModule`` subclasses) and optimiser recipes."""

from __future__ import annotations

from edar_rl.objectives.edar_loss import (
    PAPER_LAMBDA,
    EDARLoss,
    effect_cosine_loss,
    make_edar_optimizer,
    masked_action_mse,
)
from edar_rl.objectives.flow_matching import FlowMatchingLoss

__all__ = ["EDARLoss", "FlowMatchingLoss", "PAPER_LAMBDA", "effect_cosine_loss", "make_edar_optimizer", "masked_action_mse"]
