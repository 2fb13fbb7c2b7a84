"""Action and state normalisation statistics: computed once per dataset, applied in one place.

The statistics are computed when a dataset is written (see :mod:`edar_rl.data.format`),
stored in its ``meta.json`` and copied into every checkpoint trained on it (as the JSON-safe
dict of :meth:`NormalizationStats.to_dict`), so that a policy executed in an environment
un-normalises its actions with exactly the numbers it was trained with. The module sits at the
package's top level because both the datasets (:mod:`edar_rl.data`) and the env transforms
(:mod:`edar_rl.envs`) apply it.

Two modes:

- ``"mean_std"`` (default): ``x_n = (x - mean) / std``. EDAR regresses chunks with an MSE and
  its latent flow-matching prior starts from ``N(0, I)``: unit-variance targets fit both, and
  the mapping is affine so padded (repeated) actions stay consistent.
- ``"quantile"``: ``x_n = 2 (x - q01) / (q99 - q01) - 1``, the pi0 / LeRobot convention, robust
  to a few outlier actions; values outside the 1-99 % range map outside ``[-1, 1]`` (no clip,
  so the map is invertible).

Dimensions whose spread is (almost) zero -- a gripper that never moves, a constant state entry
-- get a unit scale instead of a division by ~0: they are centred but not blown up.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from edar_rl.errors import missing_key_error

__all__ = ["FeatureStats", "NormalizationStats", "NormalizationMode"]

NormalizationMode = Literal["mean_std", "quantile"]

_FIELDS = ("mean", "std", "min", "max", "q01", "q99")
# Quantiles on more rows than this are estimated on an evenly strided subset: exact enough for
# a 1 % quantile and keeps memory flat on multi-million-frame datasets.
_MAX_QUANTILE_ROWS = 2_000_000


@dataclass(frozen=True)
class FeatureStats:
    """Per-dimension statistics of one feature (``[D]`` float32 tensors).

    Args:
        mean: per-dimension mean.
        std: per-dimension standard deviation (population, ``ddof=0``).
        min: per-dimension minimum.
        max: per-dimension maximum.
        q01: per-dimension 1 % quantile.
        q99: per-dimension 99 % quantile.
        count: number of rows the statistics were computed on.
    """

    mean: torch.Tensor
    std: torch.Tensor
    min: torch.Tensor
    max: torch.Tensor
    q01: torch.Tensor
    q99: torch.Tensor
    count: int

    @classmethod
    def from_data(cls, data: torch.Tensor | np.ndarray) -> FeatureStats:
        """Compute the statistics of ``data`` shaped ``[T, D]`` (or ``[T]``, one dimension).

        Examples:
            >>> s = FeatureStats.from_data(torch.tensor([[0.0], [2.0]]))
            >>> s.mean, s.std
            (tensor([1.]), tensor([1.]))
        """
        x = torch.as_tensor(np.asarray(data), dtype=torch.float64)
        if x.ndim == 1:
            x = x.unsqueeze(-1)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(
                f"FeatureStats.from_data expects a non-empty [T, D] array, got shape {tuple(x.shape)}."
            )
        if not torch.isfinite(x).all():
            bad = (~torch.isfinite(x)).any(0).nonzero().flatten().tolist()
            raise ValueError(f"Non-finite values in dimensions {bad}: clean the data before computing statistics.")
        xq = x
        if x.shape[0] > _MAX_QUANTILE_ROWS:
            xq = x[:: math.ceil(x.shape[0] / _MAX_QUANTILE_ROWS)]
        q = torch.quantile(xq, torch.tensor([0.01, 0.99], dtype=torch.float64), dim=0)
        f32 = torch.float32
        return cls(
            mean=x.mean(0).to(f32),
            std=x.std(0, correction=0).to(f32),
            min=x.min(0).values.to(f32),
            max=x.max(0).values.to(f32),
            q01=q[0].to(f32),
            q99=q[1].to(f32),
            count=int(x.shape[0]),
        )

    @property
    def dim(self) -> int:
        return int(self.mean.shape[-1])

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {name: [float(v) for v in getattr(self, name).tolist()] for name in _FIELDS}
        out["count"] = self.count
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FeatureStats:
        missing = [name for name in (*_FIELDS, "count") if name not in d]
        if missing:
            raise missing_key_error(f"Feature statistics miss the fields {missing}", d, noun="Fields")
        return cls(
            **{name: torch.tensor(d[name], dtype=torch.float32) for name in _FIELDS},
            count=int(d["count"]),
        )


class NormalizationStats:
    """Normalisation statistics of a dataset's features, and the one place they are applied.

    Args:
        features: statistics by feature name; ``"action"`` is required, ``"state"`` and
            ``"sim_state"`` are the other names the datasets write.
        mode: ``"mean_std"`` (default) or ``"quantile"``; see the module docstring.
        eps: spreads (``std`` or ``q99 - q01``) below this count as zero and get a unit scale.

    Examples:
        >>> actions = torch.randn(100, 4) * 3 + 1
        >>> stats = NormalizationStats.from_data(action=actions, state=torch.randn(100, 4))
        >>> a_n = stats.normalize_action(actions)
        >>> torch.allclose(stats.unnormalize_action(a_n), actions, atol=1e-5)
        True
        >>> stats2 = NormalizationStats.from_dict(stats.to_dict())  # JSON-safe round trip
    """

    def __init__(
        self,
        features: Mapping[str, FeatureStats],
        *,
        mode: NormalizationMode = "mean_std",
        eps: float = 1e-6,
    ) -> None:
        if mode not in ("mean_std", "quantile"):
            raise ValueError(f"Unknown normalisation mode {mode!r}: use 'mean_std' or 'quantile'.")
        if "action" not in features:
            raise missing_key_error("NormalizationStats needs 'action' statistics", features, noun="Features")
        self.features: dict[str, FeatureStats] = dict(features)
        self.mode: NormalizationMode = mode
        self.eps = float(eps)
        self._affine: dict[str, tuple[torch.Tensor, torch.Tensor]] = {
            name: self._compute_affine(stats) for name, stats in self.features.items()
        }

    @classmethod
    def from_data(
        cls,
        *,
        action: torch.Tensor | np.ndarray,
        state: torch.Tensor | np.ndarray | None = None,
        sim_state: torch.Tensor | np.ndarray | None = None,
        mode: NormalizationMode = "mean_std",
        eps: float = 1e-6,
    ) -> NormalizationStats:
        """Compute the statistics of ``[T, D]`` arrays (all frames of a dataset)."""
        feats = {"action": FeatureStats.from_data(action)}
        if state is not None:
            feats["state"] = FeatureStats.from_data(state)
        if sim_state is not None:
            feats["sim_state"] = FeatureStats.from_data(sim_state)
        return cls(feats, mode=mode, eps=eps)

    def _compute_affine(self, s: FeatureStats) -> tuple[torch.Tensor, torch.Tensor]:
        # x_n = (x - center) / scale for both modes: one code path for apply and undo.
        if self.mode == "mean_std":
            center, spread = s.mean, s.std
        else:
            center, spread = (s.q99 + s.q01) / 2, (s.q99 - s.q01) / 2
        scale = torch.where(spread > self.eps, spread, torch.ones_like(spread))
        return center.clone(), scale

    def _affine_of(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        if name not in self._affine:
            raise missing_key_error(f"No normalisation statistics for {name!r}", self._affine, noun="Features")
        return self._affine[name]

    def _get(self, name: str, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        center, scale = self._affine_of(name)
        if x.shape[-1] != center.shape[-1]:
            raise ValueError(
                f"{name!r} has {x.shape[-1]} dimensions but its statistics have {center.shape[-1]}: "
                "were these statistics computed on another dataset?"
            )
        return center.to(device=x.device, dtype=x.dtype), scale.to(device=x.device, dtype=x.dtype)

    def affine(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """``(center, scale)`` of feature ``name``: ``x_n = (x - center) / scale``.

        For transforms that apply the same map inside an env (TorchRL's ``ObservationNorm``).
        """
        center, scale = self._affine_of(name)
        return center.clone(), scale.clone()

    def normalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """Normalise ``x`` (``[..., D]``) with the statistics of feature ``name``."""
        center, scale = self._get(name, x)
        return (x - center) / scale

    def unnormalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """Undo :meth:`normalize`."""
        center, scale = self._get(name, x)
        return x * scale + center

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return self.normalize("action", action)

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return self.unnormalize("action", action)

    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        return self.normalize("state", state)

    def unnormalize_state(self, state: torch.Tensor) -> torch.Tensor:
        return self.unnormalize("state", state)

    def has(self, name: str) -> bool:
        return name in self.features

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (plain lists and floats), to store in ``meta.json`` and checkpoints."""
        return {
            "mode": self.mode,
            "eps": self.eps,
            "features": {name: s.to_dict() for name, s in self.features.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NormalizationStats:
        if "features" not in d:
            raise missing_key_error("Not a NormalizationStats dict: no 'features' entry", d)
        return cls(
            {name: FeatureStats.from_dict(s) for name, s in d["features"].items()},
            mode=d.get("mode", "mean_std"),
            eps=float(d.get("eps", 1e-6)),
        )

    def with_mode(self, mode: NormalizationMode) -> NormalizationStats:
        """The same statistics applied in another mode."""
        return NormalizationStats(self.features, mode=mode, eps=self.eps)

    def __repr__(self) -> str:
        dims = {name: s.dim for name, s in self.features.items()}
        return f"{type(self).__name__}(mode={self.mode!r}, dims={dims})"
