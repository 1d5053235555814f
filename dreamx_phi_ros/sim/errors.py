"""Errors of the simulator: one type, a :class:`~dreamx_phi_ros.errors.DreamXError`."""

from __future__ import annotations

from dreamx_phi_ros.errors import DreamXError


class SimError(DreamXError):
    """Bad simulator input (config, scene, camera, bag path) or a failed simulation."""
