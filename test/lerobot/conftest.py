"""Shared helpers of the converter tests: write synthetic bags, run the command in-process."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from dreamx_phi_ros.lerobot.synthetic import SyntheticBag, write_bag

# the test modules import ``convert_helpers`` by name (pytest runs with --import-mode=importlib)
sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture
def make_bag(tmp_path: Path) -> Callable[..., Path]:
    """make_bag(name, **SyntheticBag fields) -> path of a freshly written bag."""
    counter = [0]

    def make(name: str | None = None, extra: Any = (), **fields: Any) -> Path:
        counter[0] += 1
        path = tmp_path / (name or f"bag{counter[0]}")
        return write_bag(path, SyntheticBag(**fields), extra=extra)

    return make


@pytest.fixture
def write_config(tmp_path: Path) -> Callable[[str], Path]:
    """write_config(yaml_text) -> path of a topic map file."""

    def write(text: str) -> Path:
        path = tmp_path / "topics.yaml"
        path.write_text(text, encoding="utf-8")
        return path

    return write
