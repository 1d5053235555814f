"""Synthetic bags on the topic contract, written with ``rosbags`` (tests, benchmark, quickstart).

Everything is a known function of time so a converted dataset can be checked against it:
colour frame i of camera c is uniform grey ``frame_value(i, c)``; TCP position of arm a is
``pose_at(t, a)``; gripper opening ``gripper_at(t, a)``; a plan published at time t holds
``plan_len`` poses ``pose_at(t + j * period, a)`` lifted by ``PLAN_LIFT`` in z.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)
PLAN_LIFT = 0.05
ARMS = ("left", "right")


@dataclass(frozen=True, kw_only=True, slots=True)
class SyntheticBag:
    """What to write (all times in seconds from ``start_s``)."""

    storage: Literal["mcap", "sqlite3"] = "mcap"
    compress: bool = False
    cameras: Sequence[str] = ("top",)
    size: tuple[int, int] = (48, 64)
    frames: int = 12
    camera_hz: float = 30.0
    state_hz: float = 60.0
    raw: bool = False
    depth: bool = False
    mask: bool = False
    instruction: str | None = "pick up the cube"
    plans: bool = True
    plan_len: int = 10
    plan_period: float = 0.1
    start_s: float = 100.0
    textured: bool = False
    """Camera-like frames (smooth colour blobs moving sideways; for the benchmark) instead of
    uniform grey."""
    drop_frames: tuple[int, ...] = ()
    """Camera frames left out (gaps for staleness and splitting tests)."""
    resize_at: int | None = None
    """From this camera frame on, images are half the size (an error case)."""
    raw_encoding: str | None = None
    """Encoding name written into raw images instead of rgb8 (an error case)."""


def frame_value(i: int, cam_index: int) -> int:
    """Grey level of colour frame i of the camera at ``cam_index``."""
    return int(20 + (i * 9 + cam_index * 40) % 200)


def pose_at(t: float, arm: int) -> np.ndarray:
    """[x, y, z, qx, qy, qz, qw] of arm ``arm`` at time t (s since start)."""
    yaw = 0.5 * t + arm
    return np.array(
        [
            0.1 + 0.02 * t,
            (-0.2 if arm == 0 else 0.2),
            0.3 + 0.01 * t,
            0.0,
            0.0,
            np.sin(yaw / 2),
            np.cos(yaw / 2),
        ]
    )


def gripper_at(t: float, arm: int) -> float:
    """Gripper opening in [0, 1] of arm ``arm`` at time t."""
    return float(0.5 + 0.4 * np.sin(t + arm))


def _header(t_ns: int, frame: str = "world") -> Any:
    return TS.types["std_msgs/msg/Header"](
        stamp=TS.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
        frame_id=frame,
    )


def _pose(v: np.ndarray) -> Any:
    point = TS.types["geometry_msgs/msg/Point"](x=float(v[0]), y=float(v[1]), z=float(v[2]))
    quat = TS.types["geometry_msgs/msg/Quaternion"](
        x=float(v[3]), y=float(v[4]), z=float(v[5]), w=float(v[6])
    )
    return TS.types["geometry_msgs/msg/Pose"](position=point, orientation=quat)


def image_msg(array: np.ndarray, t_ns: int, *, raw: bool, kind: str = "rgb") -> Any:
    """A contract image message (rgb8/mono8/16UC1 raw, or jpeg/png CompressedImage)."""
    header = _header(t_ns, "camera")
    if raw:
        encoding = {"rgb": "rgb8", "mask": "mono8", "depth": "16UC1"}[kind]
        channels = 3 if kind == "rgb" else 1
        data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        return TS.types["sensor_msgs/msg/Image"](
            header=header,
            height=array.shape[0],
            width=array.shape[1],
            encoding=encoding,
            is_bigendian=0,
            step=array.shape[1] * channels * array.dtype.itemsize,
            data=data,
        )
    if kind == "depth":
        _, buf = cv2.imencode(".png", array)
        fmt = "16UC1; png compressed"
    else:
        bgr = cv2.cvtColor(array, cv2.COLOR_RGB2BGR) if kind == "rgb" else array
        _, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
        fmt = "jpeg"
    return TS.types["sensor_msgs/msg/CompressedImage"](header=header, format=fmt, data=buf.reshape(-1))


def write_bag(path: Path, spec: SyntheticBag, *, extra: Sequence[tuple[str, str, float, Any]] = ()) -> Path:
    """Write a bag at ``path``; ``extra`` adds (topic, msgtype, time s, message) entries."""
    storage = StoragePlugin.MCAP if spec.storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(path, version=9, storage_plugin=storage)
    if spec.compress:
        writer.set_compression(CompressionMode.FILE, CompressionFormat.ZSTD)
    h, w = spec.size
    rng = np.random.default_rng(0)
    texture = None
    if spec.textured:  # smooth colour blobs, camera-like rather than noise
        small = rng.integers(0, 255, size=(h // 16 + 1, w // 16 + 1, 3), dtype=np.uint8)
        texture = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    entries: list[tuple[float, str, str, Any]] = []
    duration = (spec.frames - 1) / spec.camera_hz
    suffix = "image" if spec.raw else "image/compressed"
    for c, cam in enumerate(spec.cameras):
        for i in range(spec.frames):
            if i in spec.drop_frames:
                continue
            t = i / spec.camera_hz
            tn = round((spec.start_s + t) * 1e9)
            if texture is not None:
                rgb = np.roll(texture, i * 3, axis=1)
            else:
                rgb = np.full((h, w, 3), frame_value(i, c), dtype=np.uint8)
            if spec.resize_at is not None and i >= spec.resize_at:
                rgb = np.ascontiguousarray(rgb[::2, ::2])
            itype = "sensor_msgs/msg/Image" if spec.raw else "sensor_msgs/msg/CompressedImage"
            image = image_msg(rgb, tn, raw=spec.raw)
            if spec.raw_encoding is not None:
                image.encoding = spec.raw_encoding
            entries.append((t, f"/observation/{cam}/{suffix}", itype, image))
            if spec.depth:
                depth = np.full((h, w), 500 + 10 * i, dtype=np.uint16)
                dsuffix = "depth" if spec.raw else "depth/compressed"
                entries.append(
                    (
                        t,
                        f"/observation/{cam}/{dsuffix}",
                        itype,
                        image_msg(depth, tn, raw=spec.raw, kind="depth"),
                    )
                )
            if spec.mask:
                mask = np.zeros((h, w), dtype=np.uint8)
                mask[: (i % h) + 1, : w // 2] = 255
                entries.append(
                    (
                        t,
                        f"/observation/{cam}/mask",
                        "sensor_msgs/msg/Image",
                        image_msg(mask, tn, raw=True, kind="mask"),
                    )
                )
    n_state = int(np.floor(duration * spec.state_hz + 1e-9)) + 1
    for k in range(n_state):
        t = k / spec.state_hz
        tn = round((spec.start_s + t) * 1e9)
        for a, arm in enumerate(ARMS):
            msg = TS.types["geometry_msgs/msg/PoseStamped"](header=_header(tn), pose=_pose(pose_at(t, a)))
            entries.append((t, f"/observation/{arm}_ee", "geometry_msgs/msg/PoseStamped", msg))
        js = TS.types["sensor_msgs/msg/JointState"](
            header=_header(tn),
            name=list(ARMS),
            position=np.array([gripper_at(t, 0), gripper_at(t, 1)]),
            velocity=np.zeros(0),
            effort=np.zeros(0),
        )
        entries.append((t, "/observation/grippers", "sensor_msgs/msg/JointState", js))
    if spec.instruction is not None:
        entries.append(
            (
                -0.01,
                "/instruction",
                "std_msgs/msg/String",
                TS.types["std_msgs/msg/String"](data=spec.instruction),
            )
        )
    if spec.plans:
        t = 0.0
        while t <= duration:
            tn = round((spec.start_s + t) * 1e9)
            for a, arm in enumerate(ARMS):
                poses = []
                for j in range(spec.plan_len):
                    v = pose_at(t + j * spec.plan_period, a)
                    v[2] += PLAN_LIFT
                    poses.append(_pose(v))
                entries.append(
                    (
                        t,
                        f"/plan/{arm}",
                        "geometry_msgs/msg/PoseArray",
                        TS.types["geometry_msgs/msg/PoseArray"](header=_header(tn), poses=poses),
                    )
                )
            points = []
            for j in range(spec.plan_len):
                dt = j * spec.plan_period
                points.append(
                    TS.types["trajectory_msgs/msg/JointTrajectoryPoint"](
                        positions=np.array([gripper_at(t + dt, 0), gripper_at(t + dt, 1)]),
                        velocities=np.zeros(0),
                        accelerations=np.zeros(0),
                        effort=np.zeros(0),
                        time_from_start=TS.types["builtin_interfaces/msg/Duration"](
                            sec=int(dt), nanosec=round((dt - int(dt)) * 1e9)
                        ),
                    )
                )
            entries.append(
                (
                    t,
                    "/plan/gripper",
                    "trajectory_msgs/msg/JointTrajectory",
                    TS.types["trajectory_msgs/msg/JointTrajectory"](
                        header=_header(tn), joint_names=list(ARMS), points=points
                    ),
                )
            )
            t += 0.25
    for topic, msgtype, t, msg in extra:
        entries.append((t, topic, msgtype, msg))
    entries.sort(key=lambda e: e[0])
    with writer:
        connections: dict[str, Any] = {}
        for t, topic, msgtype, msg in entries:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=TS)
            recv = round((spec.start_s + t) * 1e9) + 1_000_000  # 1 ms transport delay
            writer.write(connections[topic], recv, TS.serialize_cdr(msg, msgtype))
    return path
