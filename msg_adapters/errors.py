"""The adapters' exceptions. Messages name the field, the value found and what was expected."""

from __future__ import annotations


class AdapterError(ValueError):
    """A message could not be converted: its content is not what the adapter expects."""


class EncodingError(AdapterError):
    """An image encoding is unknown, or does not match the array's dtype or channels."""


class ImageLayoutError(AdapterError):
    """Image size, step or data length are inconsistent."""


class CompressionError(AdapterError):
    """A CompressedImage could not be encoded or decoded."""


class PoseError(AdapterError):
    """A pose is not a finite rigid transform (NaN, non-unit quaternion, bad matrix, empty array)."""


class JointError(AdapterError):
    """Joint names or positions are missing, duplicated, mismatched or out of range."""


class InstructionError(AdapterError):
    """An instruction string is empty or too long."""
