"""Benchmarks: scripts that print figures. Run from the repository root: python -m bench.NAME."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """``--model``, ``--candidates`` and ``--camera``: what every candidate-set bench reads."""
    parser.add_argument("--model", type=Path, required=True, help="model checkpoint folder")
    parser.add_argument("--candidates", type=Path, nargs="+", required=True,
                        help="candidate-set bags of `dreamx-phi sim candidates`")
    parser.add_argument("--camera", default=None,
                        help="default: the camera the model was trained on (angle if none)")
