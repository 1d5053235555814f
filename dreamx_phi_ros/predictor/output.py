"""Output messages of the predictor node (see docs/node.md for the contract).

Per rollout of a plan with stamp s, period p and horizon T the node publishes, in this order:

1. ``prediction/image``: T ``sensor_msgs/Image`` (rgb8), frame k stamped ``s + k * p``, in k order;
2. ``prediction/filmstrip``: one ``sensor_msgs/Image`` of height ``T * H`` (the frames stacked
   top to bottom), stamped ``s``: the whole rollout in one atomic message;
3. ``prediction/rollout``: one ``diagnostic_msgs/DiagnosticStatus`` stamped nowhere but naming
   ``plan_stamp_ns`` in its values: the completion signal (level OK, message ``complete``) or the
   reason the plan was not served (level WARN, message ``dropped: <reason>``).

All frames copy ``header.frame_id`` from the camera image the prediction started from.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import Image
from std_msgs.msg import Header

ROLLOUT_STATUS_NAME = "dreamx_phi/rollout"


def make_time(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def rgb_image(frame: npt.NDArray[np.uint8], stamp_ns: int, frame_id: str) -> Image:
    """(H, W, 3) uint8 -> rgb8 Image."""
    height, width = int(frame.shape[0]), int(frame.shape[1])
    msg = Image(
        header=Header(stamp=make_time(stamp_ns), frame_id=frame_id),
        height=height,
        width=width,
        encoding="rgb8",
        is_bigendian=0,
        step=width * 3,
    )
    msg.data = np.ascontiguousarray(frame, dtype=np.uint8).tobytes()
    return msg


def frame_messages(
    frames: npt.NDArray[np.uint8], stamps_ns: list[int], frame_id: str
) -> list[Image]:
    """One Image per predicted frame, frame k stamped ``stamps_ns[k]``."""
    return [rgb_image(frames[k], stamps_ns[k], frame_id) for k in range(frames.shape[0])]


def filmstrip_message(frames: npt.NDArray[np.uint8], plan_stamp_ns: int, frame_id: str) -> Image:
    """(T, H, W, 3) -> one rgb8 Image of height T * H, stamped with the plan stamp."""
    count, height, width = (int(v) for v in frames.shape[:3])
    return rgb_image(frames.reshape(count * height, width, 3), plan_stamp_ns, frame_id)


def filmstrip_frames(msg: Image, frames: int) -> npt.NDArray[np.uint8]:
    """Inverse of :func:`filmstrip_message`: (T, H, W, 3) view of a filmstrip."""
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    return data.reshape(frames, int(msg.height) // frames, int(msg.width), 3)


def rollout_status(
    plan_stamp_ns: int, *, ok: bool, message: str, model: str, values: Mapping[str, object]
) -> DiagnosticStatus:
    """The completion (or drop) notice of one plan."""
    pairs = {"plan_stamp_ns": plan_stamp_ns, **values}
    return DiagnosticStatus(
        level=DiagnosticStatus.OK if ok else DiagnosticStatus.WARN,
        name=ROLLOUT_STATUS_NAME,
        message=message,
        hardware_id=model,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in pairs.items()],
    )


def status_values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def diagnostics_array(
    stamp_ns: int,
    *,
    name: str,
    level: bytes,
    message: str,
    model: str,
    values: Mapping[str, object],
) -> DiagnosticArray:
    status = DiagnosticStatus(
        level=level,
        name=name,
        message=message,
        hardware_id=model,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()],
    )
    return DiagnosticArray(header=Header(stamp=make_time(stamp_ns)), status=[status])


def stamp_ns_of(msg: Image) -> int:
    """A message's header stamp in nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
