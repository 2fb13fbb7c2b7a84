"""Environments (``edar_rl.envs.libs``) and the EDAR env transforms (``edar_rl.envs.transforms``).

The transforms are resolved lazily (``from edar_rl.envs import LatentActionTransform`` works)
so that the simulator wrappers import without the model stack.
"""

from __future__ import annotations

import importlib
from typing import Any

from edar_rl.envs.libs import *  # noqa: F401,F403 - the public wrappers, listed in libs.__all__
from edar_rl.envs.libs import __all__ as _libs_all

__all__ = list(_libs_all)


def __getattr__(name: str) -> Any:
    if name.startswith("_"):
        raise AttributeError(name)
    transforms = importlib.import_module("edar_rl.envs.transforms")
    try:
        return getattr(transforms, name)
    except AttributeError:
        raise AttributeError(f"module 'edar_rl.envs' has no attribute {name!r}") from None
