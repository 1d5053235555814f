"""Shared fixtures of the model tests; makes this folder's `model_helpers` importable.

pytest runs with ``--import-mode=importlib``, which does not put test folders on sys.path.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from model.config import ModelConfig, preset

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    # Tiny models are dominated by per-op overhead; on a shared 2-core CPU two OpenMP threads made
    # a tiny rollout ~50x slower than one (measured), so the model tests run single-threaded.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def tiny() -> ModelConfig:
    return preset("tiny")
