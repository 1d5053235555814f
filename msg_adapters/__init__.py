"""ROS 2 messages <-> numpy arrays, as pure functions.

Every function works on rclpy message objects and on rosbags-deserialised messages alike (they
share field names). Builders take ``flavour="rclpy"`` or ``flavour="rosbags"`` to choose which
kind of message they return. Nothing here imports rclpy or torch.
"""

from __future__ import annotations

from msg_adapters.errors import (
    AdapterError,
    CompressionError,
    EncodingError,
    ImageLayoutError,
    InstructionError,
    JointError,
    PoseError,
)
from msg_adapters.flavour import Flavour

__all__ = [
    "AdapterError",
    "CompressionError",
    "EncodingError",
    "Flavour",
    "ImageLayoutError",
    "InstructionError",
    "JointError",
    "PoseError",
]
