"""Deserialised ROS messages -> numpy, the only place the converter looks inside messages.

Messages come from ``rosbags`` (same field names as rclpy). Images become HxWx3 uint8 RGB
(colour), HxW uint8 (mask) or HxW float32 metres (depth). Poses become [x, y, z, qx, qy, qz, qw].
"""

from __future__ import annotations

import struct
from typing import Any

import cv2
import numpy as np

from dreamx_phi_ros.lerobot.errors import BagError

_CHANNELS = {
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "8UC1": 1,
    "8UC3": 3,
    "mono16": 1,
    "16UC1": 1,
    "32FC1": 1,
}
_DTYPES = {"mono16": np.uint16, "16UC1": np.uint16, "32FC1": np.float32}


def header_stamp_ns(rawdata: bytes | memoryview) -> int:
    """``header.stamp`` of a CDR-serialised stamped message, read without deserialising it (the
    header is the first field: 4 bytes of encapsulation, int32 sec, uint32 nanosec)."""
    if len(rawdata) < 12:
        raise BagError("message too short to hold a header (truncated data?)")
    little = rawdata[1] == 1
    sec, nsec = struct.unpack_from("<iI" if little else ">iI", rawdata, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def stamp_ns(stamp: Any) -> int:
    """A builtin_interfaces/Time as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def raw_image(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> HxWxC (or HxW) array in the message's own encoding order."""
    encoding = str(msg.encoding)
    if encoding not in _CHANNELS:
        raise BagError(f"unknown image encoding {encoding!r}; supported: {sorted(_CHANNELS)}")
    channels = _CHANNELS[encoding]
    dtype = np.dtype(_DTYPES.get(encoding, np.uint8))
    if msg.is_bigendian:
        dtype = dtype.newbyteorder(">")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < width * channels * dtype.itemsize or data.size < height * step:
        raise BagError(
            f"image {height}x{width} {encoding!r} with step {step} needs {height * step} bytes, "
            f"message has {data.size}"
        )
    rows = data[: height * step].reshape(height, step)[:, : width * channels * dtype.itemsize]
    array = (
        rows.view(dtype).reshape(height, width, channels)
        if channels > 1
        else rows.view(dtype).reshape(height, width)
    )
    return array.astype(dtype.newbyteorder("="), copy=False)


def _decode_compressed(msg: Any) -> tuple[np.ndarray, str]:
    fmt = str(msg.format)
    data = np.asarray(msg.data, dtype=np.uint8)
    if "16UC1" in fmt or "mono16" in fmt:
        array = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        kind = "16UC1"
    elif "jpeg" in fmt.lower() or "jpg" in fmt.lower() or "png" in fmt.lower() or fmt == "":
        array = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        kind = "bgr8"
    else:
        raise BagError(
            f"unknown compressed image format {fmt!r}; supported: jpeg, png, "
            "'16UC1; png compressed'"
        )
    if array is None:
        raise BagError(f"compressed image ({fmt!r}, {data.size} bytes) does not decode (corrupt?)")
    if kind == "bgr8" and array.ndim == 2:
        kind = "mono8"
    if kind == "bgr8" and array.shape[2] == 4:
        kind = "bgra8"
    return array, kind


def image_array(msg: Any) -> tuple[np.ndarray, str]:
    """Image or CompressedImage -> (array, encoding name of the array's layout)."""
    if hasattr(msg, "encoding"):
        return raw_image(msg), str(msg.encoding)
    return _decode_compressed(msg)


def to_rgb(msg: Any) -> np.ndarray:
    """Colour image -> HxWx3 uint8 RGB."""
    array, encoding = image_array(msg)
    if array.dtype != np.uint8:
        raise BagError(f"colour image with encoding {encoding!r}: expected an 8-bit encoding")
    if encoding in ("rgb8", "8UC3"):
        return array
    if encoding == "bgr8":
        return cv2.cvtColor(array, cv2.COLOR_BGR2RGB)
    if encoding == "rgba8":
        return np.ascontiguousarray(array[:, :, :3])
    if encoding == "bgra8":
        return cv2.cvtColor(array, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(array, cv2.COLOR_GRAY2RGB)


def to_depth_m(msg: Any) -> np.ndarray:
    """Depth image (16UC1 millimetres or 32FC1 metres) -> HxW float32 metres."""
    array, encoding = image_array(msg)
    if array.ndim != 2:
        raise BagError(f"depth image with encoding {encoding!r}: expected one channel")
    if array.dtype == np.uint16:
        return array.astype(np.float32) * np.float32(0.001)
    if array.dtype == np.float32:
        return np.nan_to_num(array, nan=0.0, posinf=0.0, neginf=0.0)
    raise BagError(f"depth image with encoding {encoding!r}: expected 16UC1 (mm) or 32FC1 (m)")


def to_mask(msg: Any) -> np.ndarray:
    """mono8 mask -> HxW uint8 (255 = manipulated object)."""
    array, encoding = image_array(msg)
    if array.ndim != 2 or array.dtype != np.uint8:
        raise BagError(f"mask image with encoding {encoding!r}: expected mono8")
    return array


def pose7(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> [x, y, z, qx, qy, qz, qw] float64."""
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)


def posestamped7(msg: Any) -> np.ndarray:
    """geometry_msgs/PoseStamped -> [x, y, z, qx, qy, qz, qw]."""
    return pose7(msg.pose)


def posearray7(msg: Any) -> np.ndarray:
    """geometry_msgs/PoseArray -> (N, 7)."""
    return np.array([pose7(p) for p in msg.poses], dtype=np.float64).reshape(-1, 7)


def jointstate_positions(msg: Any) -> dict[str, float]:
    """sensor_msgs/JointState -> {name: position}."""
    return {str(n): float(p) for n, p in zip(msg.name, msg.position, strict=False)}


def jointtrajectory(msg: Any) -> tuple[list[str], np.ndarray, np.ndarray]:
    """trajectory_msgs/JointTrajectory -> (names, positions (N, J), time_from_start_s (N,))."""
    names = [str(n) for n in msg.joint_names]
    positions = np.array([list(p.positions) for p in msg.points], dtype=np.float64).reshape(
        -1, len(names)
    )
    times = np.array(
        [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points],
        dtype=np.float64,
    )
    return names, positions, times


def text(msg: Any) -> str:
    """std_msgs/String -> str."""
    return str(msg.data)


def field_vector(msg: Any, path: str) -> np.ndarray:
    """A numeric field (dotted path) of any message -> 1-D float64 vector."""
    value = msg
    for part in path.split("."):
        if not hasattr(value, part):
            raise BagError(f"message {type(msg).__name__} has no field {path!r} (at {part!r})")
        value = getattr(value, part)
    try:
        return np.atleast_1d(np.asarray(value, dtype=np.float64)).reshape(-1)
    except (TypeError, ValueError):
        raise BagError(f"field {path!r} of {type(msg).__name__} is not numeric") from None
