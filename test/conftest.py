"""Test-wide ROS 2 environment: localhost discovery, a random domain, logs in a temp folder.

These must be set before rclpy initialises, so they are set when pytest imports this file.
"""

from __future__ import annotations

import os
import random
import sys
import tempfile
from collections.abc import Callable
from typing import Any

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="dreamx-ros-log-"))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# ament_index lookups (what `ros2 run` does) search AMENT_PREFIX_PATH: the venv is our prefix.
_prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
if sys.prefix not in _prefixes:
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *_prefixes])


def wire_round_trip(msg: Any, flavour: str) -> Any:
    """Serialise ``msg`` and read it back as its flavour's deserialiser returns it (CDR bytes)."""
    if flavour == "rosbags":
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_JAZZY)
        typename = msg.__msgtype__
        return store.deserialize_cdr(store.serialize_cdr(msg, typename), typename)
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


@pytest.fixture(params=["rclpy", "rosbags"])
def flavour(request: pytest.FixtureRequest) -> str:
    """Run a test on rclpy messages and on rosbags messages."""
    return str(request.param)


@pytest.fixture(scope="session")
def wire() -> Callable[[Any, str], Any]:
    """Serialise then deserialise a message, as a subscriber or a bag reader would receive it."""
    return wire_round_trip
