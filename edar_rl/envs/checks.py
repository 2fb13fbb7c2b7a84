"""Refuse non-finite observations before a policy sees them.

TorchRL's :class:`~torchrl.envs.transforms.FiniteTensorDictCheck` raises on the
first NaN/inf without saying where; this subclass names every offending entry,
how many values are bad, and what usually causes it, so a diverging simulator
or a broken sensor is reported instead of being fed to the policy.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import FiniteTensorDictCheck

__all__ = ["FiniteObservationCheck", "NonFiniteObservationError"]


class NonFiniteObservationError(ValueError):
    """An observation holds NaN or inf values."""


class FiniteObservationCheck(FiniteTensorDictCheck):
    """Raise :class:`NonFiniteObservationError` naming every entry with NaN/inf values.

    Examples:
        >>> from tensordict import TensorDict
        >>> check = FiniteObservationCheck()
        >>> check(TensorDict({"observation": {"state": torch.tensor([0.0, float("nan")])}}, []))
        Traceback (most recent call last):
        ...
        edar_rl.envs.checks.NonFiniteObservationError: non-finite observation values: ('observation', 'state') (1 of 2 values). ...
    """

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        bad = []
        for key, value in next_tensordict.items(include_nested=True, leaves_only=True):
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                finite = torch.isfinite(value)
                if not finite.all():
                    bad.append(f"{key!r} ({int((~finite).sum())} of {value.numel()} values)")
        if bad:
            raise NonFiniteObservationError(
                "non-finite observation values: " + ", ".join(bad) + ". The simulator diverged (reset it) or an "
                "upstream transform produced NaN/inf (e.g. a normalisation with zero scale); they are not passed "
                "to the policy."
            )
        return next_tensordict

    forward = _call
