"""numpy -> ROS message construction for the simulator, the one place that builds messages.

Two flavours: ``rosbags`` (dataclasses of the rosbags Jazzy typestore, for bag writing) and
``rclpy`` (the ROS 2 message classes, for the live node). Both have the same field names, so each
builder is written once over :func:`make`.
"""

from __future__ import annotations

import array
import importlib
from collections.abc import Sequence
from functools import cache
from typing import Any, Literal

import cv2
import numpy as np

from dreamx_phi_ros.sim.errors import SimError

Flavour = Literal["rclpy", "rosbags"]
NS_PER_S = 1_000_000_000


@cache
def typestore() -> Any:
    """The rosbags Jazzy typestore (message classes, serialisation, definitions)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@cache
def message_class(type_name: str, flavour: Flavour) -> Any:
    """The class of e.g. ``sensor_msgs/msg/Image`` in ``flavour``."""
    if flavour == "rosbags":
        return typestore().types[type_name]
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def make(type_name: str, flavour: Flavour, **fields: Any) -> Any:
    return message_class(type_name, flavour)(**fields)


def _bytes(data: bytes, flavour: Flavour) -> Any:
    if flavour == "rosbags":
        return np.frombuffer(data, dtype=np.uint8)
    return array.array("B", data)


def _float64s(values: Sequence[float] | np.ndarray, flavour: Flavour) -> Any:
    values = np.ascontiguousarray(values, dtype=np.float64).ravel()
    if flavour == "rosbags":
        return values
    out = array.array("d")
    out.frombytes(values.tobytes())
    return out


def time_msg(ns: int, flavour: Flavour) -> Any:
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return make("builtin_interfaces/msg/Time", flavour, sec=sec, nanosec=nanosec)


def duration_msg(ns: int, flavour: Flavour) -> Any:
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return make("builtin_interfaces/msg/Duration", flavour, sec=sec, nanosec=nanosec)


def header(stamp_ns: int, frame_id: str, flavour: Flavour) -> Any:
    return make("std_msgs/msg/Header", flavour, stamp=time_msg(stamp_ns, flavour),
                frame_id=frame_id)


def image(pixels: np.ndarray, encoding: str, stamp_ns: int, frame_id: str,
          flavour: Flavour) -> Any:
    """Raw ``sensor_msgs/Image`` (rgb8, mono8 or 16UC1, little-endian)."""
    pixels = np.ascontiguousarray(pixels)
    height, width = pixels.shape[:2]
    step = pixels.strides[0]
    return make("sensor_msgs/msg/Image", flavour, header=header(stamp_ns, frame_id, flavour),
                height=height, width=width, encoding=encoding, is_bigendian=0, step=step,
                data=_bytes(pixels.tobytes(), flavour))


def compressed(pixels: np.ndarray, stamp_ns: int, frame_id: str, flavour: Flavour, *,
               jpeg_quality: int = 90) -> Any:
    """``CompressedImage``: RGB as jpeg, uint16 depth as PNG with format "16UC1; png compressed"."""
    if pixels.dtype == np.uint16:
        ok, buf = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        fmt = "16UC1; png compressed"
    elif pixels.ndim == 3:
        ok, buf = cv2.imencode(".jpg", pixels[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        fmt = "rgb8; jpeg compressed bgr8"
    else:
        ok, buf = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        fmt = "mono8; png compressed"
    if not ok:
        raise SimError(f"OpenCV could not encode a {pixels.shape} {pixels.dtype} image as {fmt}")
    return make("sensor_msgs/msg/CompressedImage", flavour,
                header=header(stamp_ns, frame_id, flavour), format=fmt,
                data=_bytes(buf.tobytes(), flavour))


def camera_info(k: np.ndarray, height: int, width: int, stamp_ns: int, frame_id: str,
                flavour: Flavour) -> Any:
    """``CameraInfo`` of an ideal pinhole (no distortion, P = [K | 0])."""
    p = np.zeros((3, 4))
    p[:, :3] = k
    roi = make("sensor_msgs/msg/RegionOfInterest", flavour, x_offset=0, y_offset=0, height=0,
               width=0, do_rectify=False)
    return make("sensor_msgs/msg/CameraInfo", flavour, header=header(stamp_ns, frame_id, flavour),
                height=height, width=width, distortion_model="plumb_bob",
                d=_float64s(np.zeros(5), flavour), k=_float64s(k, flavour),
                r=_float64s(np.eye(3), flavour), p=_float64s(p, flavour), binning_x=0,
                binning_y=0, roi=roi)


def pose(pos: np.ndarray, quat_xyzw: np.ndarray, flavour: Flavour) -> Any:
    point = make("geometry_msgs/msg/Point", flavour, x=float(pos[0]), y=float(pos[1]),
                 z=float(pos[2]))
    quat = make("geometry_msgs/msg/Quaternion", flavour, x=float(quat_xyzw[0]),
                y=float(quat_xyzw[1]), z=float(quat_xyzw[2]), w=float(quat_xyzw[3]))
    return make("geometry_msgs/msg/Pose", flavour, position=point, orientation=quat)


def pose_stamped(pos: np.ndarray, quat_xyzw: np.ndarray, stamp_ns: int, frame_id: str,
                 flavour: Flavour) -> Any:
    return make("geometry_msgs/msg/PoseStamped", flavour,
                header=header(stamp_ns, frame_id, flavour), pose=pose(pos, quat_xyzw, flavour))


def pose_array(positions: np.ndarray, quats_xyzw: np.ndarray, stamp_ns: int, frame_id: str,
               flavour: Flavour) -> Any:
    poses = [pose(p, q, flavour) for p, q in zip(positions, quats_xyzw, strict=True)]
    return make("geometry_msgs/msg/PoseArray", flavour,
                header=header(stamp_ns, frame_id, flavour), poses=poses)


def joint_state(names: Sequence[str], positions: np.ndarray, stamp_ns: int,
                flavour: Flavour) -> Any:
    return make("sensor_msgs/msg/JointState", flavour, header=header(stamp_ns, "", flavour),
                name=list(names), position=_float64s(positions, flavour),
                velocity=_float64s([], flavour), effort=_float64s([], flavour))


def joint_trajectory(names: Sequence[str], positions: np.ndarray, period_ns: int, stamp_ns: int,
                     flavour: Flavour) -> Any:
    """One point per row of ``positions`` (N, J), at time_from_start = k * period."""
    points = [
        make("trajectory_msgs/msg/JointTrajectoryPoint", flavour,
             positions=_float64s(row, flavour), velocities=_float64s([], flavour),
             accelerations=_float64s([], flavour), effort=_float64s([], flavour),
             time_from_start=duration_msg(k * period_ns, flavour))
        for k, row in enumerate(np.asarray(positions, dtype=np.float64))
    ]
    return make("trajectory_msgs/msg/JointTrajectory", flavour,
                header=header(stamp_ns, "world", flavour), joint_names=list(names), points=points)


def string(text: str, flavour: Flavour) -> Any:
    return make("std_msgs/msg/String", flavour, data=text)
