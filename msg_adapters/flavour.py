"""Message construction for the two flavours we meet: rclpy classes and rosbags dataclasses.

Readers need no flavour: both kinds expose the same field names. Builders do, because the
classes differ: rclpy messages come from the ROS 2 message packages (``sensor_msgs.msg.Image``),
rosbags messages from its Jazzy typestore. Builders always pass every field, since rosbags
dataclasses have no defaults.
"""

from __future__ import annotations

import array
import importlib
from functools import cache
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

Flavour = Literal["rclpy", "rosbags"]
FLAVOURS: tuple[Flavour, ...] = ("rclpy", "rosbags")


@cache
def _rosbags_types() -> dict[str, Any]:
    from rosbags.typesys import Stores, get_typestore

    return dict(get_typestore(Stores.ROS2_JAZZY).types)


@cache
def message_class(type_name: str, flavour: Flavour) -> Any:
    """The class of ``type_name`` (e.g. ``"sensor_msgs/msg/Image"``) in ``flavour``."""
    if flavour == "rosbags":
        try:
            return _rosbags_types()[type_name]
        except KeyError:
            raise ValueError(f"unknown message type {type_name!r} in the rosbags Jazzy store") from None
    if flavour == "rclpy":
        package, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    raise ValueError(f"flavour must be one of {FLAVOURS}, got {flavour!r}")


def make(type_name: str, flavour: Flavour, **fields: Any) -> Any:
    """Build a message of ``type_name`` with every field given."""
    return message_class(type_name, flavour)(**fields)


def uint8_sequence(data: bytes | npt.NDArray[np.uint8], flavour: Flavour) -> Any:
    """A ``uint8[]`` field value: a numpy array for rosbags, an ``array.array('B')`` for rclpy."""
    if flavour == "rosbags":
        return np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
    return array.array("B", data if isinstance(data, bytes) else data.tobytes())


def float64_sequence(values: npt.ArrayLike, flavour: Flavour) -> Any:
    """A ``float64[]`` field value: a numpy array for rosbags, an ``array.array('d')`` for rclpy."""
    values = np.ascontiguousarray(values, dtype=np.float64).ravel()
    if flavour == "rosbags":
        return values
    out = array.array("d")
    out.frombytes(values.tobytes())
    return out
