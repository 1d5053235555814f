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

import array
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


class ImageWriter:
    """One rgb8 ``Image`` that is filled in place for every publish.

    A publisher copies a message when it publishes it, so the node fills the same message and
    its data buffer again for the next frame instead of allocating new ones: a fresh 627 kB
    filmstrip took about 1.3 ms to build, mostly the pages of new buffers, and a refill 0.2 ms
    (docs/budgets.md, "The node's overhead"). The returned message is valid until the next fill.
    """

    def __init__(self) -> None:
        self.msg = Image(encoding="rgb8", is_bigendian=0)

    def fill(self, frame: npt.NDArray[np.uint8], stamp_ns: int, frame_id: str) -> Image:
        """(H, W, 3) uint8 -> the message, stamped ``stamp_ns``."""
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"an rgb8 image needs a (H, W, 3) uint8 frame, got {frame.dtype} "
                             f"{tuple(frame.shape)}")
        height, width = int(frame.shape[0]), int(frame.shape[1])
        msg = self.msg
        msg.header.stamp = make_time(stamp_ns)
        msg.header.frame_id = frame_id
        msg.height, msg.width, msg.step = height, width, width * 3
        if len(msg.data) != frame.size:
            msg.data = array.array("B", bytes(frame.size))
        np.frombuffer(msg.data, dtype=np.uint8)[:] = frame.reshape(-1)
        return msg

    def fill_filmstrip(self, frames: npt.NDArray[np.uint8], plan_stamp_ns: int,
                       frame_id: str) -> Image:
        """(T, H, W, 3) -> the message as one image of height T * H, stamped with the plan."""
        count, height, width = (int(v) for v in frames.shape[:3])
        return self.fill(frames.reshape(count * height, width, 3), plan_stamp_ns, frame_id)


def filmstrip_frames(msg: Image, frames: int) -> npt.NDArray[np.uint8]:
    """Inverse of :meth:`ImageWriter.fill_filmstrip`: (T, H, W, 3) view of a filmstrip."""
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
