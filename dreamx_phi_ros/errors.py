"""The application's exception hierarchy; the CLI prints these as one line, without a traceback."""

from __future__ import annotations

import re


class DreamXError(Exception):
    """Base class of every error the application raises on purpose (bad input, bad files)."""


def ros_arguments_error(error: Exception) -> str:
    """One line for ROS arguments that rcl refused (``--ros-args --params-file`` naming no
    readable YAML file, ``-p`` without ``name:=value``, a trailing ``-r``): rcl's message
    without the source locations it appends (``, at /path/file.c:123``)."""
    text = " ".join(str(error).split())
    text = re.sub(r",? at \S+\.c:\d+", "", text).strip()
    text = re.sub(r"^Failed to parse ROS arguments:\s*", "", text)
    return f"bad ROS arguments: {text}"
