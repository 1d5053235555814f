"""The converter's errors: one base class, a few kinds a caller may want to tell apart."""

from __future__ import annotations

from dreamx_phi_ros.errors import DreamXError


class ConvertError(DreamXError):
    """Base class of every error of the bag -> LeRobot converter."""


class ConfigError(ConvertError):
    """The topic map (YAML) or a command-line option is invalid."""


class BagError(ConvertError):
    """A bag cannot be read, or its content breaks the topic contract."""


class DatasetError(ConvertError):
    """A LeRobot dataset on disk is missing, incomplete or not in the expected format."""
