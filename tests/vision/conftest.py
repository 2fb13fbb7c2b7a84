"""Vision tests run offline: no Hugging Face Hub access, ever."""

from __future__ import annotations

import os

# huggingface_hub reads these at import time, so set them before transformers loads.
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["TRANSFORMERS_OFFLINE"] = "1"

import sys
from pathlib import Path

# the project runs pytest with --import-mode=importlib: make the stand-in env helper importable
# (in this process and in ParallelEnv workers, which inherit sys.path).
sys.path.insert(0, str(Path(__file__).parent))
