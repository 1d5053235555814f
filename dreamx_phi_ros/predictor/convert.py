"""Message -> numpy conversion for the predictor's inputs, with the node's validation rules.

The functions read fields only (duck typing), so they take rclpy messages and rosbags-deserialised
messages alike. Every rejection raises :class:`InputError` whose ``reason`` is the diagnostics
counter it increments.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from dreamx_phi_ros.errors import DreamXError

#: How far a quaternion's norm may stray from 1 before the pose is rejected (it is renormalised).
QUATERNION_TOLERANCE = 1e-3

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


class InputError(DreamXError):
    """An input message the node refuses; ``reason`` names the diagnostics counter."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def duration_s(duration: Any) -> float:
    """builtin_interfaces/Duration -> seconds."""
    return float(duration.sec) + float(duration.nanosec) * 1e-9


def image_to_rgb(msg: Any) -> npt.NDArray[np.uint8]:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) -> (H, W, 3) uint8 RGB."""
    encoding = str(msg.encoding).lower()
    channels = _CHANNELS.get(encoding)
    if channels is None:
        raise InputError(
            "bad_encoding",
            f"image encoding {msg.encoding!r} is not supported; expected one of "
            f"{sorted(_CHANNELS)}",
        )
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data,
                         dtype=np.uint8)
    if height <= 0 or width <= 0 or step < width * channels or data.size < step * height:
        raise InputError(
            "bad_image",
            f"image is {width}x{height} {encoding} with step {step} but carries {data.size} "
            f"bytes; expected at least {width * channels} bytes per row",
        )
    rows = data[: step * height].reshape(height, step)[:, : width * channels]
    array = rows.reshape(height, width, channels)
    if encoding == "rgb8":
        return array
    if encoding == "bgr8":
        return array[:, :, ::-1]
    if encoding == "rgba8":
        return array[:, :, :3]
    if encoding == "bgra8":
        return array[:, :, 2::-1]
    return np.repeat(array, 3, axis=2)


def compressed_to_rgb(msg: Any) -> npt.NDArray[np.uint8]:
    """sensor_msgs/CompressedImage (jpeg or png, colour or grey) -> (H, W, 3) uint8 RGB."""
    fmt = str(msg.format).lower()
    if "16uc1" in fmt or "32fc1" in fmt:
        raise InputError(
            "bad_encoding", f"compressed image format {msg.format!r} is depth, expected colour"
        )
    buffer = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    decoded = cv2.imdecode(buffer, cv2.IMREAD_COLOR) if buffer.size else None
    if decoded is None:
        raise InputError(
            "bad_image", f"compressed image ({msg.format!r}, {buffer.size} bytes) does not decode"
        )
    return np.ascontiguousarray(decoded[:, :, ::-1])


def fit_frame(frame: npt.NDArray[np.uint8], size: tuple[int, int]) -> npt.NDArray[np.uint8]:
    """Resize an (h, w, 3) frame to the model's (H, W) (area filter when shrinking)."""
    height, width = size
    if frame.shape[:2] == (height, width):
        return np.ascontiguousarray(frame)
    shrink = frame.shape[0] > height or frame.shape[1] > width
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    resized = cv2.resize(np.ascontiguousarray(frame), (width, height), interpolation=interpolation)
    return np.asarray(resized, dtype=np.uint8)


def quaternion_matrix(x: float, y: float, z: float, w: float) -> npt.NDArray[np.float64]:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def poses_to_matrices(poses: Any, *, where: str) -> npt.NDArray[np.float64]:
    """A sequence of geometry_msgs/Pose -> (N, 4, 4); NaN or non-unit quaternions raise."""
    values = np.array(
        [
            [p.position.x, p.position.y, p.position.z,
             p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
            for p in poses
        ],
        dtype=np.float64,
    ).reshape(-1, 7)
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise InputError("non_finite", f"{where}: pose {bad} has a NaN or infinite value")
    norms = np.linalg.norm(values[:, 3:], axis=1)
    off = np.abs(norms - 1.0) > QUATERNION_TOLERANCE
    if off.any():
        bad = int(np.flatnonzero(off)[0])
        raise InputError(
            "bad_quaternion",
            f"{where}: pose {bad} has a quaternion of norm {norms[bad]:.6f}; expected a unit "
            f"quaternion (|norm - 1| <= {QUATERNION_TOLERANCE})",
        )
    matrices = np.tile(np.eye(4), (values.shape[0], 1, 1))
    for i, (x, y, z, qx, qy, qz, qw) in enumerate(values):
        n = norms[i]
        matrices[i, :3, :3] = quaternion_matrix(qx / n, qy / n, qz / n, qw / n)
        matrices[i, :3, 3] = (x, y, z)
    return matrices


def trajectory_to_arrays(
    msg: Any,
) -> tuple[list[str], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """trajectory_msgs/JointTrajectory -> (names, positions (N, J), time_from_start (N,) s)."""
    names = [str(n) for n in msg.joint_names]
    points = list(msg.points)
    for i, point in enumerate(points):
        if len(point.positions) != len(names):
            raise InputError(
                "bad_gripper",
                f"gripper trajectory point {i} has {len(point.positions)} positions for "
                f"{len(names)} joint names {names}",
            )
    positions = np.array([list(p.positions) for p in points], dtype=np.float64).reshape(
        len(points), len(names)
    )
    times = np.array([duration_s(p.time_from_start) for p in points], dtype=np.float64)
    if not (np.isfinite(positions).all() and np.isfinite(times).all()):
        raise InputError("non_finite", "gripper trajectory has a NaN or infinite value")
    return names, positions, times
