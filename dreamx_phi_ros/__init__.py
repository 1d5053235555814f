"""DreamX-Phi ROS: an action-conditioned video world model on a ROS 2 graph."""

from __future__ import annotations

__version__ = "0.1.0"
