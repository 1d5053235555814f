"""Message -> numpy conversion of the predictor's inputs, on top of ``msg_adapters``.

The adapters do the conversion and the checks (encodings, layout, NaN, unit quaternions, joint
names); this module turns their errors into :class:`InputError`, whose ``reason`` is the
diagnostics counter the node increments, and fits camera frames to the model's size. The
functions read message fields only, so rclpy and rosbags-deserialised messages both work.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from dreamx_phi_ros.errors import DreamXError
from msg_adapters.compressed import compressed_to_array
from msg_adapters.errors import (
    AdapterError,
    CompressionError,
    EncodingError,
    ImageLayoutError,
    JointError,
    PoseError,
)
from msg_adapters.header import stamp_to_ns
from msg_adapters.image import image_to_array, to_rgb
from msg_adapters.joints import jointtrajectory_to_arrays
from msg_adapters.pose import posearray_to_matrices

#: adapter error type -> diagnostics reason
_REASONS: tuple[tuple[type[AdapterError], str], ...] = (
    (EncodingError, "bad_encoding"),
    (ImageLayoutError, "bad_image"),
    (CompressionError, "bad_image"),
    (PoseError, "bad_pose"),
    (JointError, "bad_gripper"),
)


class InputError(DreamXError):
    """An input message the node refuses; ``reason`` names the diagnostics counter."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def _refuse(error: AdapterError, where: str) -> InputError:
    reason = next((r for kind, r in _REASONS if isinstance(error, kind)), "bad_input")
    return InputError(reason, f"{where}: {error}")


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return stamp_to_ns(stamp)


def image_to_rgb(msg: Any) -> npt.NDArray[np.uint8]:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) -> (H, W, 3) uint8 RGB."""
    try:
        return to_rgb(image_to_array(msg), str(msg.encoding))
    except AdapterError as error:
        raise _refuse(error, "camera image") from error


def compressed_to_rgb(msg: Any) -> npt.NDArray[np.uint8]:
    """sensor_msgs/CompressedImage (jpeg or png, colour or grey) -> (H, W, 3) uint8 RGB."""
    try:
        array = compressed_to_array(msg)
    except AdapterError as error:
        raise _refuse(error, "camera image") from error
    if array.dtype != np.uint8:
        raise InputError("bad_encoding", f"camera image: compressed image ({msg.format!r}) "
                         f"decodes to {array.dtype}; expected an 8-bit colour image")
    if array.ndim == 2:
        return np.repeat(array[:, :, None], 3, axis=2)
    return np.ascontiguousarray(array[:, :, :3])


def fit_frame(frame: npt.NDArray[np.uint8], size: tuple[int, int]) -> npt.NDArray[np.uint8]:
    """Resize an (h, w, 3) frame to the model's (H, W) (area filter when shrinking)."""
    height, width = size
    if frame.shape[:2] == (height, width):
        return np.ascontiguousarray(frame)
    shrink = frame.shape[0] > height or frame.shape[1] > width
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    resized = cv2.resize(np.ascontiguousarray(frame), (width, height), interpolation=interpolation)
    return np.asarray(resized, dtype=np.uint8)


def posearray_to_poses(msg: Any, *, where: str) -> npt.NDArray[np.float64]:
    """geometry_msgs/PoseArray -> (N, 4, 4); NaN, non-unit quaternions or no poses raise."""
    try:
        return posearray_to_matrices(msg)
    except AdapterError as error:
        raise _refuse(error, where) from error


def trajectory_to_arrays(
    msg: Any, *, where: str = "plan/gripper"
) -> tuple[list[str], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """trajectory_msgs/JointTrajectory -> (names, positions (N, J), time_from_start (N,) s)."""
    try:
        return jointtrajectory_to_arrays(msg)
    except AdapterError as error:
        raise _refuse(error, where) from error
