"""Suite-wide set-up: headless rendering and offline hubs, before any simulator is imported."""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend at import time; without a display only EGL/OSMesa work.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# Nothing in the tests may reach a model hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
