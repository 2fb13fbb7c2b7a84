"""Makes this folder's stand-in helpers importable (pytest runs with --import-mode=importlib).

Spawned evaluation workers inherit ``sys.path``, so the stand-ins also unpickle there.
"""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = str(Path(__file__).parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)
