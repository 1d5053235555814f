"""numpy -> ROS message construction for the simulator: the one module that builds messages.

Everything goes through :mod:`msg_adapters` (flavour ``rosbags`` for bag writing, ``rclpy`` for
the live node); only ``CameraInfo``, which has no adapter, is assembled here from the adapters'
primitives. Adapter errors are translated into :class:`~dreamx_phi_ros.sim.errors.SimError`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from functools import cache, wraps
from typing import Any, Literal, ParamSpec, TypeVar

import numpy as np

from dreamx_phi_ros.sim import geometry as geo
from dreamx_phi_ros.sim.errors import SimError
from msg_adapters.compressed import array_to_compressed
from msg_adapters.errors import AdapterError
from msg_adapters.flavour import Flavour, float64_sequence, make
from msg_adapters.flavour import message_class as _message_class
from msg_adapters.header import make_header, ns_to_time
from msg_adapters.image import array_to_image
from msg_adapters.joints import arrays_to_jointtrajectory, dict_to_jointstate
from msg_adapters.pose import matrices_to_posearray, matrix_to_posestamped
from msg_adapters.text import instruction_to_string

__all__ = ["Flavour", "message_class", "typestore"]
NS_PER_S = 1_000_000_000
P = ParamSpec("P")
R = TypeVar("R")


def _translated(fn: Callable[P, R]) -> Callable[P, R]:
    @wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return fn(*args, **kwargs)
        except AdapterError as error:
            raise SimError(f"cannot build a message in {fn.__name__}: {error}") from error
    return wrapper


@cache
def typestore() -> Any:
    """The rosbags Jazzy typestore (message classes, serialisation, definitions)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def message_class(type_name: str, flavour: Flavour) -> Any:
    """The class of e.g. ``sensor_msgs/msg/Image`` in ``flavour``."""
    return _message_class(type_name, flavour)


def time_msg(ns: int, flavour: Flavour) -> Any:
    return ns_to_time(ns, flavour)


@_translated
def image(pixels: np.ndarray, encoding: str, stamp_ns: int, frame_id: str,
          flavour: Flavour) -> Any:
    """Raw ``sensor_msgs/Image`` (rgb8, mono8 or 16UC1)."""
    return array_to_image(pixels, encoding, stamp_ns=stamp_ns, frame_id=frame_id, flavour=flavour)


@_translated
def compressed(pixels: np.ndarray, stamp_ns: int, frame_id: str, flavour: Flavour, *,
               jpeg_quality: int = 90) -> Any:
    """``CompressedImage``: RGB as jpeg, uint16 depth as PNG ("16UC1; png compressed")."""
    fmt: Literal["jpeg", "png"] = "png" if pixels.dtype == np.uint16 or pixels.ndim == 2 else "jpeg"
    return array_to_compressed(pixels, fmt, quality=jpeg_quality, stamp_ns=stamp_ns,
                               frame_id=frame_id, flavour=flavour)


def camera_info(k: np.ndarray, height: int, width: int, stamp_ns: int, frame_id: str,
                flavour: Flavour) -> Any:
    """``CameraInfo`` of an ideal pinhole (no distortion, P = [K | 0])."""
    p = np.zeros((3, 4))
    p[:, :3] = k
    roi = make("sensor_msgs/msg/RegionOfInterest", flavour, x_offset=0, y_offset=0, height=0,
               width=0, do_rectify=False)
    return make("sensor_msgs/msg/CameraInfo", flavour,
                header=make_header(stamp_ns, frame_id, flavour), height=height, width=width,
                distortion_model="plumb_bob", d=float64_sequence(np.zeros(5), flavour),
                k=float64_sequence(k, flavour), r=float64_sequence(np.eye(3), flavour),
                p=float64_sequence(p, flavour), binning_x=0, binning_y=0, roi=roi)


def _matrix(pos: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return geo.pose_matrix(np.asarray(pos), np.array([q[3], q[0], q[1], q[2]]))


@_translated
def pose_stamped(pos: np.ndarray, quat_xyzw: np.ndarray, stamp_ns: int, frame_id: str,
                 flavour: Flavour) -> Any:
    return matrix_to_posestamped(_matrix(pos, quat_xyzw), stamp_ns=stamp_ns, frame_id=frame_id,
                                 flavour=flavour)


@_translated
def pose_array(matrices: np.ndarray, stamp_ns: int, frame_id: str, flavour: Flavour) -> Any:
    """``PoseArray`` of (N, 4, 4) poses."""
    return matrices_to_posearray(matrices, stamp_ns=stamp_ns, frame_id=frame_id, flavour=flavour)


@_translated
def joint_state(names: Sequence[str], positions: np.ndarray, stamp_ns: int,
                flavour: Flavour) -> Any:
    return dict_to_jointstate({n: float(v) for n, v in zip(names, positions, strict=True)},
                              stamp_ns=stamp_ns, frame_id="", flavour=flavour)


@_translated
def joint_trajectory(names: Sequence[str], positions: np.ndarray, period_ns: int, stamp_ns: int,
                     flavour: Flavour) -> Any:
    """One point per row of ``positions`` (N, J), at time_from_start = k * period."""
    count = np.asarray(positions).shape[0]
    times = np.arange(count) * (period_ns / NS_PER_S)
    return arrays_to_jointtrajectory(names, positions, times, stamp_ns=stamp_ns,
                                     frame_id="world", flavour=flavour)


@_translated
def instruction(text: str, flavour: Flavour) -> Any:
    """``std_msgs/String`` carrying a language instruction (checked by the adapter)."""
    return instruction_to_string(text, flavour=flavour)


def json_string(document: object, flavour: Flavour) -> Any:
    """``std_msgs/String`` carrying ``document`` as compact JSON with sorted keys."""
    return make("std_msgs/msg/String", flavour, data=json.dumps(document, sort_keys=True))
