"""sensor_msgs/CompressedImage (JPEG, PNG) <-> numpy arrays, through OpenCV.

``format`` follows image_transport's convention, ``"<encoding>; <codec> compressed <stored>"``
(e.g. ``"rgb8; jpeg compressed bgr8"``, ``"16UC1; png compressed"``); a bare ``"jpeg"`` or
``"png"`` is accepted too. Colour images decode to RGB (H, W, 3) uint8, mono to (H, W) uint8,
16-bit PNG (depth in mm) to (H, W) uint16. ``compressedDepth`` payloads (a 12-byte header before
the PNG) are read as well: ``"16UC1; compressedDepth png"`` (ROS 2 Jazzy on) and
``"16UC1; compressedDepth"`` (Humble, Iron and ROS 1 name no codec; the payload is a PNG).
"""

from __future__ import annotations

from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from msg_adapters.errors import CompressionError, EncodingError
from msg_adapters.flavour import Flavour, make, uint8_sequence
from msg_adapters.header import copy_header, make_header

Codec = Literal["jpeg", "png"]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
COMPRESSED_DEPTH_HEADER_BYTES = 12


def parse_format(fmt: str) -> tuple[str | None, Codec]:
    """(original encoding or None, codec) of a CompressedImage ``format`` string."""
    text = fmt.strip().lower()
    original = fmt.split(";", 1)[0].strip() if ";" in fmt else None
    if "compresseddepth" in text:
        # "16UC1; compressedDepth png" (Jazzy on), or "16UC1; compressedDepth" (a PNG too: Humble,
        # Iron and ROS 1 name no codec)
        codec = text.split("compresseddepth", 1)[1].split()
        if not codec or codec[0] == "png":
            return original, "png"
        raise EncodingError(
            f"CompressedImage.format {fmt!r}: compressedDepth {codec[0]} is not supported; "
            "expected compressedDepth png (or 'compressedDepth' alone, a PNG too)"
        )
    if "jpeg" in text or "jpg" in text:
        return original, "jpeg"
    if "png" in text:
        return original, "png"
    raise EncodingError(
        f"CompressedImage.format {fmt!r} names no supported codec; expected jpeg or png "
        "(e.g. 'rgb8; jpeg compressed bgr8' or '16UC1; png compressed')"
    )


def compressed_to_array(msg: Any) -> npt.NDArray[Any]:
    """Decode a CompressedImage to RGB (H, W, 3) uint8, mono (H, W) uint8 or (H, W) uint16."""
    original, _ = parse_format(str(msg.format))
    payload = np.frombuffer(memoryview(msg.data).cast("B"), dtype=np.uint8)
    if payload.size == 0:
        raise CompressionError(f"CompressedImage.data is empty (format {msg.format!r})")
    if "compresseddepth" in str(msg.format).lower():
        if original == "32FC1":
            raise CompressionError(
                f"CompressedImage.format {msg.format!r}: 32FC1 compressedDepth stores quantised "
                "inverse depth, which is not decoded here; expected 16UC1 compressedDepth or a "
                "plain png/jpeg")
        if payload[:8].tobytes() != PNG_SIGNATURE:
            payload = payload[COMPRESSED_DEPTH_HEADER_BYTES:]
        if payload.size == 0:
            raise CompressionError(f"CompressedImage.data holds only the compressedDepth header "
                                   f"(format {msg.format!r}); expected a PNG after it")
    try:
        image = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED)
    except cv2.error as error:
        image = None
        detail = f" ({error.err})"
    else:
        detail = ""
    if image is None:
        raise CompressionError(
            f"CompressedImage.data ({payload.size} bytes, format {msg.format!r}) could not be "
            f"decoded: the payload is corrupt or not of the stated codec{detail}"
        )
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    if original in ("mono8", "8UC1") and image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    result: npt.NDArray[Any] = image
    return result


def array_to_compressed(
    array: npt.NDArray[Any],
    fmt: Codec = "jpeg",
    *,
    quality: int = 90,
    header: Any = None,
    frame_id: str = "",
    stamp_ns: int = 0,
    flavour: Flavour = "rclpy",
) -> Any:
    """Encode an RGB (H, W, 3) or mono (H, W) uint8 array, or a (H, W) uint16 one (PNG only)."""
    array = np.asarray(array)
    if fmt not in ("jpeg", "png"):
        raise EncodingError(f"fmt {fmt!r} is not supported; expected 'jpeg' or 'png'")
    if not 0 <= quality <= 100:
        raise EncodingError(f"quality={quality} is out of range; expected 0..100")
    if array.ndim == 3 and array.shape[2] == 3 and array.dtype == np.uint8:
        encoding, stored, pixels = "rgb8", "bgr8", cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    elif array.ndim == 2 and array.dtype == np.uint8:
        encoding, stored, pixels = "mono8", "mono8", array
    elif array.ndim == 2 and array.dtype == np.uint16:
        if fmt != "png":
            raise EncodingError("a uint16 (depth) image can only be compressed as png, not jpeg")
        encoding, stored, pixels = "16UC1", "", array
    else:
        raise EncodingError(
            f"array of shape {array.shape} and dtype {array.dtype} cannot be compressed; expected "
            "(H, W, 3) uint8 RGB, (H, W) uint8 mono, or (H, W) uint16"
        )
    if pixels.shape[0] == 0 or pixels.shape[1] == 0:
        raise EncodingError(f"array shape {array.shape} is empty; expected height, width > 0")
    params = ([cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg"
              else [cv2.IMWRITE_PNG_COMPRESSION, 1])
    ok, encoded = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", pixels, params)
    if not ok:
        raise CompressionError(f"OpenCV failed to encode a {array.shape} {array.dtype} image as {fmt}")
    format_string = f"{encoding}; {fmt} compressed {stored}".rstrip()
    head = (copy_header(header, flavour) if header is not None
            else make_header(stamp_ns, frame_id, flavour))
    return make("sensor_msgs/msg/CompressedImage", flavour, header=head, format=format_string,
                data=uint8_sequence(encoded.reshape(-1), flavour))
