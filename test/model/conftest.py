"""Shared fixtures of the model tests."""

from __future__ import annotations

import pytest

from model.config import ModelConfig, preset


@pytest.fixture
def tiny() -> ModelConfig:
    return preset("tiny")
