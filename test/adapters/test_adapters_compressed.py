"""sensor_msgs/CompressedImage adapter: PNG exact, JPEG close, depth PNG, and bad input."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from msg_adapters.compressed import array_to_compressed, compressed_to_array, parse_format
from msg_adapters.errors import CompressionError, EncodingError
from msg_adapters.flavour import make, uint8_sequence
from msg_adapters.header import make_header

SHAPES = {"rgb": (3,), "mono": (), "depth": ()}


@pytest.mark.parametrize(("kind", "dtype"), [("rgb", np.uint8), ("mono", np.uint8), ("depth", np.uint16)])
@pytest.mark.parametrize("flavour_name", ["rclpy", "rosbags"])
@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_png_round_trip_is_exact(kind: str, dtype: type, flavour_name: str, data: st.DataObject,
                                 wire: Callable[[Any, str], Any]) -> None:
    hw = data.draw(st.tuples(st.integers(1, 12), st.integers(1, 12)))
    array = data.draw(arrays(dtype, (*hw, *SHAPES[kind])))
    msg = wire(array_to_compressed(array, "png", flavour=flavour_name), flavour_name)
    out = compressed_to_array(msg)
    np.testing.assert_array_equal(out, array)
    assert out.dtype == array.dtype


def test_jpeg_round_trip_is_close(flavour: str) -> None:
    yy, xx = np.mgrid[0:48, 0:64]
    smooth = np.stack([xx * 4, yy * 5, (xx + yy) * 2], axis=-1).astype(np.uint8)
    msg = array_to_compressed(smooth, "jpeg", quality=95, flavour=flavour)
    assert msg.format == "rgb8; jpeg compressed bgr8"
    out = compressed_to_array(msg)
    assert out.shape == smooth.shape
    assert np.abs(out.astype(int) - smooth.astype(int)).mean() < 2.0  # channel order kept (RGB)


def test_format_strings() -> None:
    assert parse_format("rgb8; jpeg compressed bgr8") == ("rgb8", "jpeg")
    assert parse_format("16UC1; png compressed") == ("16UC1", "png")
    assert parse_format("jpeg") == (None, "jpeg")
    assert array_to_compressed(np.zeros((2, 2), np.uint16), "png").format == "16UC1; png compressed"


def test_compressed_depth_header_is_skipped(flavour: str) -> None:
    depth = (np.arange(20, dtype=np.uint16).reshape(4, 5) * 321)
    png = array_to_compressed(depth, "png", flavour=flavour)
    payload = bytes(12) + memoryview(png.data).cast("B").tobytes()
    msg = make("sensor_msgs/msg/CompressedImage", flavour,
               header=make_header(0, "", flavour), format="16UC1; compressedDepth png",
               data=uint8_sequence(payload, flavour))
    np.testing.assert_array_equal(compressed_to_array(msg), depth)


def _compressed(flavour: str, fmt: str, payload: bytes) -> Any:
    return make("sensor_msgs/msg/CompressedImage", flavour, header=make_header(0, "", flavour),
                format=fmt, data=uint8_sequence(payload, flavour))


def test_corrupt_payload(flavour: str) -> None:
    with pytest.raises(CompressionError, match=r"could not be decoded: the payload is corrupt"):
        compressed_to_array(_compressed(flavour, "jpeg", b"\xff\xd8 definitely not a jpeg"))


def test_empty_payload(flavour: str) -> None:
    with pytest.raises(CompressionError, match="CompressedImage.data is empty"):
        compressed_to_array(_compressed(flavour, "png", b""))


def test_unknown_codec(flavour: str) -> None:
    with pytest.raises(EncodingError, match="format 'theora' names no supported codec"):
        compressed_to_array(_compressed(flavour, "theora", b"123"))


def test_depth_cannot_be_jpeg() -> None:
    with pytest.raises(EncodingError, match="uint16 .depth. image can only be compressed as png"):
        array_to_compressed(np.zeros((4, 4), np.uint16), "jpeg")


def test_unsupported_array() -> None:
    with pytest.raises(EncodingError, match=r"shape \(4, 4, 2\) and dtype uint8 cannot be compressed"):
        array_to_compressed(np.zeros((4, 4, 2), np.uint8), "png")


def test_a_compressed_depth_message_without_its_png_is_named(flavour: str) -> None:
    from msg_adapters.flavour import make
    from msg_adapters.header import make_header

    def depth(fmt: str, data: bytes) -> Any:
        return make("sensor_msgs/msg/CompressedImage", flavour,
                    header=make_header(0, "", flavour), format=fmt,
                    data=np.frombuffer(data, np.uint8) if flavour == "rosbags" else data)

    with pytest.raises(CompressionError, match="only the compressedDepth header"):
        compressed_to_array(depth("16UC1; compressedDepth png", bytes(12)))
    with pytest.raises(CompressionError, match="could not be decoded"):
        compressed_to_array(depth("16UC1; compressedDepth png", bytes(13)))
    with pytest.raises(CompressionError, match="32FC1 compressedDepth stores quantised inverse"):
        compressed_to_array(depth("32FC1; compressedDepth png", bytes(40)))


@pytest.mark.parametrize("fmt", ["16UC1; compressedDepth", "16UC1; compressedDepth png"])
def test_compressed_depth_with_or_without_its_codec_name(flavour: str, fmt: str) -> None:
    # Humble and Iron's compressed_depth_image_transport write "16UC1; compressedDepth" (no codec
    # name, a PNG after the 12-byte header); Jazzy on names it: "16UC1; compressedDepth png".
    depth = np.arange(20, dtype=np.uint16).reshape(4, 5) * 321
    png = memoryview(array_to_compressed(depth, "png").data).cast("B").tobytes()
    msg = _compressed(flavour, fmt, bytes(12) + png)
    assert parse_format(fmt) == ("16UC1", "png")
    np.testing.assert_array_equal(compressed_to_array(msg), depth)


def test_compressed_depth_rvl_is_refused_by_name(flavour: str) -> None:
    with pytest.raises(EncodingError, match="compressedDepth rvl is not supported"):
        compressed_to_array(_compressed(flavour, "16UC1; compressedDepth rvl", bytes(40)))
