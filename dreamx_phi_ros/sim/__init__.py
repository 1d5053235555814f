"""The bimanual MuJoCo simulator: scripted demonstrations and candidate plans as ROS 2 bags.

MuJoCo picks its OpenGL backend when it is first imported, so the headless default (EGL when no
display is set and ``MUJOCO_GL`` is unset) is applied here, before any module imports mujoco.
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

# Load the bag writer's zstd before any OpenGL driver can: Mesa pulls in the system libzstd,
# and a compressor module loaded after it binds to that library, whose (equally valid) output
# differs byte for byte. Importing it first keeps same-seed bags byte-identical in every process.
import rosbags.rosbag2  # noqa: F401
