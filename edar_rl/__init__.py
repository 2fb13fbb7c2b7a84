"""edar_rl: Environment-Dependent Action Representations as a TorchRL extension."""

from __future__ import annotations

__version__ = "0.1.0"
