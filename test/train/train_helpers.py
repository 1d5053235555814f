"""Small helpers shared by the training tests."""

from __future__ import annotations

from model.data import SyntheticClips


def tiny_clips(n: int = 3) -> SyntheticClips:
    """``n`` synthetic clips of 9 frames at 32x32, the tiny preset's size."""
    return SyntheticClips(n, frames=9, height=32, width=32)


def quiet(_: str) -> None:
    """A trainer log that prints nothing."""
