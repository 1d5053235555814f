"""The application's exception hierarchy; the CLI prints these as one line, without a traceback."""

from __future__ import annotations


class DreamXError(Exception):
    """Base class of every error the application raises on purpose (bad input, bad files)."""
