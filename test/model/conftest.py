"""Shared fixtures of the model tests (`model_helpers` is importable through pyproject's pythonpath)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from model.config import ModelConfig, preset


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
