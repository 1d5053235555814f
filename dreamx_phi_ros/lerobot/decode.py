"""Deserialised ROS messages -> numpy, the only place the converter looks inside messages.

Messages come from ``rosbags`` (same field names as rclpy) and are read with ``msg_adapters``;
its errors become ``BagError``. Images become HxWx3 uint8 RGB
(colour), HxW uint8 (mask) or HxW float32 metres (depth). Poses become [x, y, z, qx, qy, qz, qw].
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from types import SimpleNamespace
from typing import Any

import av
import cv2
import numpy as np

from dreamx_phi_ros.lerobot.errors import BagError
from msg_adapters import compressed, header, image, joints, pose
from msg_adapters import text as textmsg
from msg_adapters.errors import AdapterError


@contextmanager
def _adapted() -> Iterator[None]:
    """Message-adapter errors become BagError (the caller adds the bag and topic)."""
    try:
        yield
    except AdapterError as error:
        raise BagError(str(error)) from None


def header_stamp_ns(rawdata: bytes | memoryview) -> int:
    """``header.stamp`` of a CDR-serialised stamped message, read without deserialising it (the
    header is the first field: 4 bytes of encapsulation, int32 sec, uint32 nanosec)."""
    if len(rawdata) < 12:
        raise BagError("message too short to hold a header (truncated data?)")
    little = rawdata[1] == 1
    sec, nsec = struct.unpack_from("<iI" if little else ">iI", rawdata, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def _header_end(rawdata: bytes | memoryview) -> int:
    """Offset (from the start of the CDR body, after the 4-byte encapsulation) just past a
    ``std_msgs/Header``: stamp (8 bytes), frame_id (uint32 length incl. NUL, then the bytes)."""
    (length,) = struct.unpack_from("<I", rawdata, 12)
    return 12 + int(length)


def _align(offset: int, size: int) -> int:
    return (offset + size - 1) // size * size


def cdr_posestamped7(rawdata: bytes | memoryview) -> np.ndarray | None:
    """[x, y, z, qx, qy, qz, qw] read straight from a little-endian CDR geometry_msgs/PoseStamped
    (20x faster than deserialising); None when the layout does not fit (use ``posestamped7``)."""
    if len(rawdata) < 16 or rawdata[1] != 1:
        return None
    start = 4 + _align(_header_end(rawdata), 8)
    if start + 56 > len(rawdata):
        return None
    return np.frombuffer(rawdata, dtype="<f8", count=7, offset=start).astype(np.float64)


def cdr_posearray7(rawdata: bytes | memoryview) -> np.ndarray | None:
    """(N, 7) poses read straight from a little-endian CDR geometry_msgs/PoseArray; None when the
    layout does not fit (use ``posearray7``)."""
    if len(rawdata) < 16 or rawdata[1] != 1:
        return None
    at = _align(_header_end(rawdata), 4)
    if 4 + at + 4 > len(rawdata):
        return None
    (count,) = struct.unpack_from("<I", rawdata, 4 + at)
    start = 4 + _align(at + 4, 8)
    if count == 0:
        return np.zeros((0, 7))
    if start + 56 * count > len(rawdata):
        return None
    return np.frombuffer(rawdata, dtype="<f8", count=7 * count, offset=start).reshape(count, 7).copy()


class _Cdr:
    """A little-endian CDR reader over a message body (alignment relative to the body start)."""

    def __init__(self, rawdata: bytes | memoryview, offset: int) -> None:
        self.raw, self.base, self.at = rawdata, 4, offset

    def _align(self, size: int) -> None:
        self.at = _align(self.at, size)

    def u32(self) -> int:
        self._align(4)
        (value,) = struct.unpack_from("<I", self.raw, self.base + self.at)
        self.at += 4
        return int(value)

    def i32(self) -> int:
        self._align(4)
        (value,) = struct.unpack_from("<i", self.raw, self.base + self.at)
        self.at += 4
        return int(value)

    def string(self) -> str:
        length = self.u32()
        start = self.base + self.at
        self.at += length
        return bytes(self.raw[start : start + max(length - 1, 0)]).decode("utf-8")

    def doubles(self) -> np.ndarray:
        count = self.u32()
        if count == 0:
            return np.zeros(0)
        self._align(8)
        values = np.frombuffer(self.raw, dtype="<f8", count=count, offset=self.base + self.at)
        self.at += 8 * count
        return values


def cdr_jointtrajectory(rawdata: bytes | memoryview) -> tuple[list[str], np.ndarray, np.ndarray] | None:
    """``jointtrajectory`` read straight from little-endian CDR bytes (10x faster than
    deserialising), checked by ``msg_adapters`` all the same; None when the bytes do not fit."""
    if len(rawdata) < 16 or rawdata[1] != 1:
        return None
    try:
        reader = _Cdr(rawdata, _header_end(rawdata))
        names = [reader.string() for _ in range(reader.u32())]
        points = []
        for _ in range(reader.u32()):
            positions = reader.doubles()
            for _ in range(3):  # velocities, accelerations, effort
                reader.doubles()
            sec, nanosec = reader.i32(), reader.u32()
            points.append(
                SimpleNamespace(
                    positions=positions, time_from_start=SimpleNamespace(sec=sec, nanosec=nanosec)
                )
            )
    except (struct.error, ValueError, UnicodeDecodeError):
        return None
    return jointtrajectory(SimpleNamespace(joint_names=names, points=points))


def stamp_ns(stamp: Any) -> int:
    """A builtin_interfaces/Time as integer nanoseconds."""
    return int(header.stamp_to_ns(stamp))


def image_array(msg: Any) -> tuple[np.ndarray, str]:
    """Image or CompressedImage -> (array, its layout: an encoding name, RGB for colour)."""
    with _adapted():
        if hasattr(msg, "encoding"):
            return image.image_to_array(msg), str(msg.encoding)
        array = compressed.compressed_to_array(msg)
    if array.ndim == 3:
        return array, "rgb8" if array.shape[2] == 3 else "rgba8"
    return array, "16UC1" if array.dtype == np.uint16 else "mono8"


def to_rgb(msg: Any) -> np.ndarray:
    """Colour image -> HxWx3 uint8 RGB."""
    array, encoding = image_array(msg)
    with _adapted():
        return image.to_rgb(array, encoding)


_Y_LUT = np.round(16 + np.arange(256) * (219 / 255)).astype(np.uint8)
_C_LUT = np.round(128 + (np.arange(256) - 128) * (224 / 255)).astype(np.uint8)
_MJPEG: dict[str, Any] = {}


def jpeg_yuv420(msg: Any) -> tuple[int, int, np.ndarray] | None:
    """(height, width, I420 planes in limited range) of a colour JPEG CompressedImage, decoded by
    FFmpeg's mjpeg decoder straight to the YUV the video encoder takes (no RGB round trip: about
    twice as fast as decoding to RGB); None for anything else (use ``to_rgb``)."""
    fmt = str(getattr(msg, "format", "")).lower()
    if not ("jpeg" in fmt or "jpg" in fmt) or fmt.split(";")[0].strip() in ("mono8", "8uc1"):
        return None
    if "ctx" not in _MJPEG:
        _MJPEG["ctx"] = av.CodecContext.create("mjpeg", "r")
    try:
        frames = _MJPEG["ctx"].decode(av.Packet(memoryview(msg.data).cast("B").tobytes()))
    except av.error.FFmpegError as error:
        _MJPEG.clear()
        raise BagError(f"JPEG ({len(msg.data)} bytes) does not decode (corrupt?): {error}") from None
    if not frames:
        raise BagError(f"JPEG ({len(msg.data)} bytes) does not decode (corrupt?)")
    frame = frames[0]
    height, width = int(frame.height), int(frame.width)
    name = frame.format.name
    if name.startswith("gray") or height % 2 or width % 2:
        return None
    full = name.startswith("yuvj")  # JPEG's full range (yuvj420p, yuvj422p, yuvj444p, ...)
    if name not in ("yuvj420p", "yuv420p"):  # other chroma layouts: resampled, range kept
        frame = frame.reformat(format="yuvj420p" if full else "yuv420p")
    planes = frame.to_ndarray()
    if full:  # full range -> limited range, as yuv420p video expects
        planes[:height] = cv2.LUT(planes[:height], _Y_LUT)
        planes[height:] = cv2.LUT(planes[height:], _C_LUT)
    return height, width, planes


def to_depth_m(msg: Any) -> np.ndarray:
    """Depth image (16UC1 millimetres or 32FC1 metres) -> HxW float32 metres. 32FC1 NaN and -Inf
    (no reading, REP 117) become 0 like a 16UC1 zero; +Inf (beyond the sensor's range) stays +Inf,
    the far end once clipped to ``depth_max_m``."""
    array, encoding = image_array(msg)
    if array.ndim != 2:
        raise BagError(f"depth image with encoding {encoding!r}: expected one channel")
    if array.dtype == np.uint16:
        return array.astype(np.float32) * np.float32(0.001)
    if array.dtype == np.float32:
        return np.nan_to_num(array, nan=0.0, posinf=np.inf, neginf=0.0)
    raise BagError(f"depth image with encoding {encoding!r}: expected 16UC1 (mm) or 32FC1 (m)")


def to_mask(msg: Any) -> np.ndarray:
    """mono8 mask -> HxW uint8 (255 = manipulated object)."""
    array, encoding = image_array(msg)
    if array.ndim != 2 or array.dtype != np.uint8:
        raise BagError(f"mask image with encoding {encoding!r}: expected mono8")
    return array


def _vectors(matrices: np.ndarray) -> np.ndarray:
    quats = pose.rotations_to_quaternions(matrices[..., :3, :3])
    return np.concatenate([matrices[..., :3, 3], quats], axis=-1)


def posestamped7(msg: Any) -> np.ndarray:
    """geometry_msgs/PoseStamped -> [x, y, z, qx, qy, qz, qw] as recorded (check a batch with
    ``checked_poses``; one message at a time is 20x slower)."""
    p, q = msg.pose.position, msg.pose.orientation
    return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)


def checked_poses(vectors: np.ndarray, what: str, names: Sequence[str] | None = None) -> np.ndarray:
    """(N, 7) recorded poses -> the same poses after msg_adapters' checks (finite, unit
    quaternion within its tolerance), quaternions normalised with w >= 0. An error names the
    pose as ``what[i]``, or ``what names[i]``."""
    with _adapted():
        return _vectors(pose.compose(vectors[:, :3], vectors[:, 3:], what=what, names=names))


def posearray7(msg: Any) -> np.ndarray:
    """geometry_msgs/PoseArray -> (N, 7) as recorded (check with ``checked_poses``)."""
    return np.array(
        [
            [
                p.position.x,
                p.position.y,
                p.position.z,
                p.orientation.x,
                p.orientation.y,
                p.orientation.z,
                p.orientation.w,
            ]
            for p in msg.poses
        ],
        dtype=np.float64,
    ).reshape(-1, 7)


def jointstate_positions(msg: Any) -> dict[str, float]:
    """sensor_msgs/JointState -> {name: position}."""
    with _adapted():
        return joints.jointstate_to_dict(msg)


def jointtrajectory(msg: Any) -> tuple[list[str], np.ndarray, np.ndarray]:
    """trajectory_msgs/JointTrajectory -> (names, positions (N, J), time_from_start_s (N,))."""
    with _adapted():
        return joints.jointtrajectory_to_arrays(msg)


def text(msg: Any) -> str:
    """std_msgs/String -> the instruction (stripped; empty is an error)."""
    with _adapted():
        return textmsg.string_to_instruction(msg)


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
