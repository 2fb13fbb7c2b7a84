"""Suite-wide set-up: headless rendering and offline hubs, before any simulator is imported."""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend at import time; without a display only EGL/OSMesa work.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# Nothing in the tests may reach a model hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# Image feature caches go outside the datasets, by default under ~/.cache: keep the suite's in a
# temporary folder of its own (worker processes inherit it).
if "EDAR_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    os.environ["EDAR_CACHE_DIR"] = tempfile.mkdtemp(prefix="edar-test-cache-")
    atexit.register(shutil.rmtree, os.environ["EDAR_CACHE_DIR"], True)
