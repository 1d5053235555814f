"""Helpers shared by the converter tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

from pathlib import Path

from dreamx_phi_ros.cli import main

ONE_CAMERA = """
cameras:
  top:
    image: [/observation/top/image/compressed, /observation/top/image]
    depth: {topics: [/observation/top/depth/compressed, /observation/top/depth], required: false}
    mask: {topics: [/observation/top/mask], required: false}
"""


def convert(*argv: str | Path) -> int:
    """Run ``dreamx-phi convert`` in-process; returns the exit status."""
    return main(["convert", *map(str, argv)])
