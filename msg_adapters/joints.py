"""trajectory_msgs/JointTrajectory and sensor_msgs/JointState <-> named per-joint arrays.

Used for gripper openings: joint names are arm names (``left``, ``right``) and positions are
openings in [0, 1] (0 closed, 1 open). ``time_from_start`` is returned in seconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from msg_adapters.errors import JointError
from msg_adapters.flavour import Flavour, float64_sequence, make
from msg_adapters.header import NS_PER_S, copy_header, make_header, ns_to_duration, stamp_to_ns

Float64Array = npt.NDArray[np.float64]


def _check_names(names: Sequence[str], what: str, expected: Sequence[str] | None) -> list[str]:
    names = [str(n) for n in names]
    if not names:
        raise JointError(f"{what}: joint names are empty; expected at least one name")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise JointError(f"{what}: joint names {duplicates} appear more than once in {names}")
    if expected is not None and sorted(names) != sorted(expected):
        raise JointError(
            f"{what}: joint names {names} do not match the expected names {list(expected)}"
        )
    return names


def _check_range(values: Float64Array, names: Sequence[str], what: str,
                 bounds: tuple[float, float] | None) -> None:
    if not np.isfinite(values).all():
        raise JointError(f"{what}: positions contain NaN or infinite values")
    if bounds is not None:
        low, high = bounds
        outside = (values < low) | (values > high)
        if outside.any():
            row, col = (int(i) for i in np.argwhere(outside)[0]) if values.ndim == 2 else (
                0, int(np.flatnonzero(outside)[0]))
            value = values[row, col] if values.ndim == 2 else values[col]
            raise JointError(
                f"{what}: position of joint {names[col]!r} is {value:.6g}; expected within "
                f"[{low}, {high}]"
            )


def jointtrajectory_to_arrays(
    msg: Any, *, expected_names: Sequence[str] | None = None,
    bounds: tuple[float, float] | None = None,
) -> tuple[list[str], Float64Array, Float64Array]:
    """(names, positions (N, J), time_from_start in s (N,)) of a ``JointTrajectory``.

    ``expected_names`` (any order) must match the message's names; rows stay in message order.
    ``time_from_start`` must strictly increase. ``bounds`` checks every position.
    """
    names = _check_names(msg.joint_names, "JointTrajectory.joint_names", expected_names)
    points = list(msg.points)
    if not points:
        raise JointError("JointTrajectory.points is empty; expected at least one point")
    positions = np.empty((len(points), len(names)), dtype=np.float64)
    times = np.empty(len(points), dtype=np.float64)
    for i, point in enumerate(points):
        row = np.asarray(point.positions, dtype=np.float64)
        if row.shape != (len(names),):
            raise JointError(
                f"JointTrajectory.points[{i}].positions has {row.size} values; expected "
                f"{len(names)} (one per joint name {names})"
            )
        positions[i] = row
        times[i] = stamp_to_ns(point.time_from_start) / NS_PER_S
    if (np.diff(times) <= 0).any():
        index = int(np.flatnonzero(np.diff(times) <= 0)[0]) + 1
        raise JointError(
            f"JointTrajectory.points[{index}].time_from_start = {times[index]:.9g} s does not "
            f"increase (previous {times[index - 1]:.9g} s); expected strictly increasing times"
        )
    _check_range(positions, names, "JointTrajectory", bounds)
    return names, positions, times


def arrays_to_jointtrajectory(
    names: Sequence[str], positions: npt.ArrayLike, times_s: npt.ArrayLike, *,
    header: Any = None, frame_id: str = "", stamp_ns: int = 0, flavour: Flavour = "rclpy",
) -> Any:
    """A ``JointTrajectory`` with one point per row of ``positions`` (N, J) at ``times_s`` (N,)."""
    names = _check_names(names, "names", None)
    values = np.asarray(positions, dtype=np.float64)
    times = np.asarray(times_s, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != len(names):
        raise JointError(f"positions: expected shape (N, {len(names)}), got {values.shape}")
    if times.shape != (values.shape[0],):
        raise JointError(f"times_s: expected shape ({values.shape[0]},), got {times.shape}")
    _check_range(values, names, "positions", None)
    if not np.isfinite(times).all():
        raise JointError(f"times_s must be finite, got {times.tolist()}")
    if (np.diff(times) <= 0).any() or (times < 0).any():
        raise JointError(f"times_s must be >= 0 and strictly increasing, got {times.tolist()}")
    empty = float64_sequence([], flavour)
    points = [
        make("trajectory_msgs/msg/JointTrajectoryPoint", flavour,
             positions=float64_sequence(row, flavour), velocities=empty, accelerations=empty,
             effort=empty, time_from_start=ns_to_duration(round(t * NS_PER_S), flavour))
        for row, t in zip(values, times, strict=True)
    ]
    head = (copy_header(header, flavour) if header is not None
            else make_header(stamp_ns, frame_id, flavour))
    return make("trajectory_msgs/msg/JointTrajectory", flavour, header=head,
                joint_names=list(names), points=points)


def jointstate_to_dict(
    msg: Any, *, expected_names: Sequence[str] | None = None,
    bounds: tuple[float, float] | None = None,
) -> dict[str, float]:
    """``{name: position}`` of a ``JointState`` (velocity and effort are ignored)."""
    names = _check_names(msg.name, "JointState.name", expected_names)
    values = np.asarray(msg.position, dtype=np.float64)
    if values.shape != (len(names),):
        raise JointError(
            f"JointState.position has {values.size} values; expected {len(names)} "
            f"(one per name {names})"
        )
    _check_range(values, names, "JointState", bounds)
    return dict(zip(names, (float(v) for v in values), strict=True))


def dict_to_jointstate(
    positions: dict[str, float], *, header: Any = None, frame_id: str = "", stamp_ns: int = 0,
    flavour: Flavour = "rclpy",
) -> Any:
    """A ``JointState`` with the given positions (empty velocity and effort)."""
    names = _check_names(list(positions), "positions", None)
    values = np.asarray([positions[n] for n in names], dtype=np.float64)
    _check_range(values, names, "positions", None)
    head = (copy_header(header, flavour) if header is not None
            else make_header(stamp_ns, frame_id, flavour))
    empty = float64_sequence([], flavour)
    return make("sensor_msgs/msg/JointState", flavour, header=head, name=names,
                position=float64_sequence(values, flavour), velocity=empty, effort=empty)
