"""Benchmarks: scripts that print figures. Run from the repository root: python -m bench.NAME."""

from __future__ import annotations

import argparse
from pathlib import Path


def positive_int(text: str) -> int:
    """An argparse type: an int >= 1 (a count, a number of threads), refused by value otherwise."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an int >= 1") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: expected an int >= 1")
    return value


def require_paths(parser: argparse.ArgumentParser, **paths: str | Path | list[Path] | None) -> None:
    """Refuse by name, after parsing and before any work starts, an option's path that names
    nothing (``model=args.model, candidates=args.candidates``; None: the option was not given)."""
    for option, value in paths.items():
        for path in value if isinstance(value, list) else [value]:
            if path is not None and not Path(path).exists():
                parser.error(f"--{option.replace('_', '-')} {path}: no such file or folder")


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """``--model``, ``--candidates`` and ``--camera``: what every candidate-set bench reads."""
    parser.add_argument("--model", type=Path, required=True, help="model checkpoint folder")
    parser.add_argument("--candidates", type=Path, nargs="+", required=True,
                        help="candidate-set bags of `dreamx-phi sim candidates`")
    parser.add_argument("--camera", default=None,
                        help="default: the camera the model was trained on (angle if none)")
