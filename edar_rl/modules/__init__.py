"""EDAR model: pure-tensor modules and their TensorDict wrappers."""

from __future__ import annotations

from edar_rl.modules.edar import EDAR, PRESETS, VARIANTS, EDARConfig
from edar_rl.modules.wrappers import EDARDecoderModule, EDAREncoderModule, EDARModule

__all__ = ["EDAR", "EDARConfig", "PRESETS", "VARIANTS", "EDARModule", "EDAREncoderModule", "EDARDecoderModule"]
