"""The bimanual MuJoCo simulator: scripted demonstrations and candidate plans as ROS 2 bags.

MuJoCo picks its OpenGL backend when it is first imported, so the headless default (EGL when no
display is set and ``MUJOCO_GL`` is unset) is applied here, before any module imports mujoco.
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
