"""The model shipped inside the package (``default_model/``, its MODEL_CARD.md): what the
predictor node, the scorer, the demo and the evaluation load when they are given no checkpoint."""

from __future__ import annotations

from pathlib import Path

from dreamx_phi_ros.errors import DreamXError

__all__ = ["DEFAULT_MODEL", "NoDefaultModelError", "default_model"]

DEFAULT_MODEL = Path(__file__).resolve().parent / "default_model"
"""Where the package keeps its default model (installed with the package's data)."""


class NoDefaultModelError(DreamXError):
    """No checkpoint was given and the package holds no default model."""


def default_model(remedy: str) -> Path:
    """The shipped model's folder, or a `NoDefaultModelError` that ends with ``remedy``."""
    folder = DEFAULT_MODEL
    if (folder / "config.json").is_file():
        return folder
    raise NoDefaultModelError(f"no checkpoint given and no default model is shipped in {folder} "
                              f"(config.json missing); {remedy}")
