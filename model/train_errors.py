"""Errors of the training code (objectives, distillation, trainer); one small hierarchy."""

from __future__ import annotations


class TrainingError(Exception):
    """Base class of every error the training code raises on purpose."""


class TrainingConfigError(TrainingError, ValueError):
    """A training config field holds a value outside its documented range."""


class TrainingInputError(TrainingError, ValueError):
    """A tensor handed to an objective has the wrong shape or content."""


class CheckpointError(TrainingError):
    """A training checkpoint is missing, incomplete or does not match the run."""


class DatasetError(TrainingError):
    """A training dataset cannot be read or holds clips the trainer cannot use."""
