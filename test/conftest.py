"""Test-wide ROS 2 environment: localhost discovery, a random domain, logs in a temp folder.

These must be set before rclpy initialises, so they are set when pytest imports this file.
"""

from __future__ import annotations

import os
import random
import sys
import tempfile

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="dreamx-ros-log-"))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# ament_index lookups (what `ros2 run` does) search AMENT_PREFIX_PATH: the venv is our prefix.
_prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
if sys.prefix not in _prefixes:
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *_prefixes])
