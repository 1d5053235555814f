"""sensor_msgs/Image <-> numpy arrays.

Arrays are (H, W, C) for multi-channel encodings and (H, W) for single-channel ones, in the
encoding's channel order (``bgr8`` stays BGR: convert with :func:`to_rgb`). Reading returns a
zero-copy view of the message buffer whenever the byte order is native, padded rows included
(the view's row stride is ``step``); byte-swapping big-endian data needs a copy.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from msg_adapters.errors import EncodingError, ImageLayoutError
from msg_adapters.flavour import Flavour, make, uint8_sequence
from msg_adapters.header import copy_header, make_header

NATIVE_BIG_ENDIAN = int(sys.byteorder == "big")


@dataclass(frozen=True, slots=True)
class PixelFormat:
    """Channels and per-channel dtype of one ROS image encoding."""

    channels: int
    dtype: np.dtype[Any]

    @property
    def bytes_per_pixel(self) -> int:
        return self.channels * self.dtype.itemsize


ENCODINGS: dict[str, PixelFormat] = {
    "rgb8": PixelFormat(3, np.dtype(np.uint8)),
    "bgr8": PixelFormat(3, np.dtype(np.uint8)),
    "rgba8": PixelFormat(4, np.dtype(np.uint8)),
    "bgra8": PixelFormat(4, np.dtype(np.uint8)),
    "mono8": PixelFormat(1, np.dtype(np.uint8)),
    "8UC1": PixelFormat(1, np.dtype(np.uint8)),
    "mono16": PixelFormat(1, np.dtype(np.uint16)),
    "16UC1": PixelFormat(1, np.dtype(np.uint16)),
    "32FC1": PixelFormat(1, np.dtype(np.float32)),
}


def pixel_format(encoding: str) -> PixelFormat:
    """The :class:`PixelFormat` of ``encoding``, or an :class:`EncodingError` listing the known ones."""
    try:
        return ENCODINGS[encoding]
    except KeyError:
        raise EncodingError(
            f"Image.encoding {encoding!r} is not supported; expected one of {sorted(ENCODINGS)}"
        ) from None


def image_to_array(msg: Any) -> npt.NDArray[Any]:
    """The pixels of a ``sensor_msgs/Image`` as an array (a view of ``msg.data`` when possible)."""
    fmt = pixel_format(str(msg.encoding))
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ImageLayoutError(f"Image is empty: height={height}, width={width}; expected both > 0")
    row_bytes = width * fmt.bytes_per_pixel
    if step < row_bytes:
        raise ImageLayoutError(
            f"Image.step={step} is smaller than width * bytes per pixel = {width} * "
            f"{fmt.bytes_per_pixel} = {row_bytes} for encoding {msg.encoding!r}"
        )
    buffer = memoryview(msg.data).cast("B")
    if buffer.nbytes != step * height:
        raise ImageLayoutError(
            f"Image.data has {buffer.nbytes} bytes; expected step * height = {step} * {height} = "
            f"{step * height} for a {width}x{height} {msg.encoding!r} image"
        )
    big_endian = bool(msg.is_bigendian) and fmt.dtype.itemsize > 1
    dtype = fmt.dtype.newbyteorder(">" if big_endian else "<")
    shape: tuple[int, ...] = (height, width, fmt.channels) if fmt.channels > 1 else (height, width)
    strides: tuple[int, ...] = (step, fmt.bytes_per_pixel, fmt.dtype.itemsize)[: len(shape)]
    view: npt.NDArray[Any] = np.ndarray(shape, dtype=dtype, buffer=buffer, strides=strides)
    if dtype.isnative:
        return view
    return view.astype(fmt.dtype)  # byte-swapped copy in native order


def array_to_image(
    array: npt.NDArray[Any],
    encoding: str,
    *,
    header: Any = None,
    frame_id: str = "",
    stamp_ns: int = 0,
    flavour: Flavour = "rclpy",
) -> Any:
    """A ``sensor_msgs/Image`` holding ``array`` (tightly packed rows, native byte order).

    ``header`` (of either flavour) is copied when given; otherwise one is made from ``stamp_ns``
    and ``frame_id``.
    """
    fmt = pixel_format(encoding)
    array = np.asarray(array)
    if array.dtype != fmt.dtype:
        raise EncodingError(
            f"array dtype {array.dtype} does not match encoding {encoding!r}; expected {fmt.dtype}"
        )
    if array.ndim == 3 and array.shape[2] == 1 and fmt.channels == 1:
        array = array[:, :, 0]
    expected_ndim = 3 if fmt.channels > 1 else 2
    if array.ndim != expected_ndim or (fmt.channels > 1 and array.shape[2] != fmt.channels):
        expected = "(H, W)" if fmt.channels == 1 else f"(H, W, {fmt.channels})"
        raise EncodingError(
            f"array shape {array.shape} does not match encoding {encoding!r}; expected {expected}"
        )
    height, width = array.shape[:2]
    if height == 0 or width == 0:
        raise ImageLayoutError(f"array shape {array.shape} is empty; expected height, width > 0")
    head = (copy_header(header, flavour) if header is not None
            else make_header(stamp_ns, frame_id, flavour))
    data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
    return make(
        "sensor_msgs/msg/Image", flavour, header=head, height=height, width=width,
        encoding=encoding, is_bigendian=NATIVE_BIG_ENDIAN if fmt.dtype.itemsize > 1 else 0,
        step=width * fmt.bytes_per_pixel, data=uint8_sequence(data, flavour),
    )


def to_rgb(array: npt.NDArray[Any], encoding: str) -> npt.NDArray[np.uint8]:
    """An (H, W, 3) uint8 RGB array from an 8-bit colour or mono image of ``encoding``."""
    fmt = pixel_format(encoding)
    if fmt.dtype != np.uint8:
        raise EncodingError(f"encoding {encoding!r} is not an 8-bit image; expected an 8-bit one")
    if encoding == "rgb8":
        return array
    if encoding == "bgr8":
        return array[:, :, ::-1]
    if encoding == "rgba8":
        return array[:, :, :3]
    if encoding == "bgra8":
        return array[:, :, 2::-1]
    return np.repeat(array[:, :, None], 3, axis=2)
