"""The model package's exception hierarchy.

`model/` sits below the application in the import graph (the application imports it, never the
reverse), so its errors have their own base, `ModelError`; the application may catch it and
re-raise it as one of its own errors. Every message names the offending field, key or value,
what was expected, and where useful the remedy.
"""

from __future__ import annotations


class ModelError(Exception):
    """Base class of every error the model package raises on purpose."""


class ModelConfigError(ModelError, ValueError):
    """A configuration field has an invalid value (names the field, the value, the expectation)."""


class ModelInputError(ModelError, ValueError):
    """An input to the model or the predictor has the wrong shape, dtype, range or horizon."""


class CheckpointError(ModelError):
    """A checkpoint folder is missing, malformed, pickled, or does not match the model."""


class TextEncoderError(ModelError):
    """A text encoder cannot be built or loaded (missing local files, unknown kind)."""
