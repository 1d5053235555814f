"""Makes the predictor tests' helpers (the deterministic model double) importable here too."""

from __future__ import annotations

import sys
from pathlib import Path

_HELPERS = str(Path(__file__).resolve().parents[1] / "predictor")
if _HELPERS not in sys.path:
    sys.path.insert(0, _HELPERS)
