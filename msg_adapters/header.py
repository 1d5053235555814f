"""std_msgs/Header and builtin_interfaces Time/Duration helpers (nanoseconds as int)."""

from __future__ import annotations

from typing import Any

from msg_adapters.errors import AdapterError
from msg_adapters.flavour import Flavour, make

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` (or ``Duration``) as integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


SEC_MAX = 2**31 - 1
"""``sec`` is an int32 in builtin_interfaces Time and Duration."""


class TimeError(AdapterError):
    """A time or duration that a ROS message cannot hold."""


def ns_to_time(ns: int, flavour: Flavour) -> Any:
    """Integer nanoseconds (>= 0, seconds within int32) as ``builtin_interfaces/Time``."""
    if ns < 0:
        raise TimeError(f"a ROS time must be >= 0 ns, got {ns}")
    sec, nanosec = divmod(int(ns), NS_PER_S)
    if sec > SEC_MAX:
        raise TimeError(f"time {ns} ns is {sec} s, beyond the int32 seconds of a ROS time "
                        f"({SEC_MAX} s)")
    return make("builtin_interfaces/msg/Time", flavour, sec=sec, nanosec=nanosec)


def ns_to_duration(ns: int, flavour: Flavour) -> Any:
    """Integer nanoseconds as ``builtin_interfaces/Duration`` (nanosec always in [0, 1e9))."""
    sec, nanosec = divmod(int(ns), NS_PER_S)
    if not -SEC_MAX - 1 <= sec <= SEC_MAX:
        raise TimeError(f"duration {ns} ns is {sec} s, beyond the int32 seconds of a ROS "
                        "duration")
    return make("builtin_interfaces/msg/Duration", flavour, sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str, flavour: Flavour) -> Any:
    """A ``std_msgs/Header`` stamped at ``stamp_ns`` in ``frame_id``."""
    return make("std_msgs/msg/Header", flavour, stamp=ns_to_time(stamp_ns, flavour),
                frame_id=frame_id)


def copy_header(header: Any, flavour: Flavour) -> Any:
    """A header of ``flavour`` with the stamp and frame_id of ``header`` (of either flavour)."""
    return make_header(stamp_to_ns(header.stamp), str(header.frame_id), flavour)
