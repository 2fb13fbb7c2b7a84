"""Vision tests run offline: no Hugging Face Hub access, ever."""

from __future__ import annotations

import os

# huggingface_hub reads these at import time, so set them before transformers loads.
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["TRANSFORMERS_OFFLINE"] = "1"
