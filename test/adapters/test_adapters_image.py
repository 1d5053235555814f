"""sensor_msgs/Image adapter: round trips for every encoding, layouts, and every bad input."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from msg_adapters.errors import EncodingError, ImageLayoutError
from msg_adapters.flavour import make, uint8_sequence
from msg_adapters.header import make_header, stamp_to_ns
from msg_adapters.image import ENCODINGS, array_to_image, image_to_array, to_rgb


def _array_strategy(encoding: str) -> st.SearchStrategy[np.ndarray]:
    fmt = ENCODINGS[encoding]
    shape = st.tuples(st.integers(1, 9), st.integers(1, 9))
    if fmt.channels > 1:
        shape = shape.map(lambda hw: (*hw, fmt.channels))
    elements = (st.floats(-1e6, 1e6, width=32) if fmt.dtype == np.float32 else None)
    return arrays(fmt.dtype, shape, elements=elements)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
@pytest.mark.parametrize("flavour_name", ["rclpy", "rosbags"])
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_round_trip_every_encoding(encoding: str, flavour_name: str, data: st.DataObject,
                                   wire: Callable[[Any, str], Any]) -> None:
    array = data.draw(_array_strategy(encoding))
    msg = array_to_image(array, encoding, frame_id="camera", stamp_ns=12_000_000_007,
                         flavour=flavour_name)
    received = wire(msg, flavour_name)
    out = image_to_array(received)
    np.testing.assert_array_equal(out, array)
    assert out.dtype == array.dtype
    assert received.encoding == encoding
    assert received.step == array.shape[1] * ENCODINGS[encoding].bytes_per_pixel
    assert received.header.frame_id == "camera"
    assert stamp_to_ns(received.header.stamp) == 12_000_000_007


def _raw_image(flavour: str, *, height: int, width: int, encoding: str, step: int, data: bytes,
               is_bigendian: int = 0) -> Any:
    return make("sensor_msgs/msg/Image", flavour, header=make_header(0, "cam", flavour),
                height=height, width=width, encoding=encoding, is_bigendian=is_bigendian,
                step=step, data=uint8_sequence(data, flavour))


def test_row_padding_is_skipped_and_read_as_a_view(flavour: str, wire: Callable[[Any, str], Any]) -> None:
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    step = 7 * 3 + 11  # 11 bytes of padding per row
    rows = np.full((5, step), 0xEE, dtype=np.uint8)
    rows[:, :21] = pixels.reshape(5, 21)
    msg = wire(_raw_image(flavour, height=5, width=7, encoding="rgb8", step=step,
                          data=rows.tobytes()), flavour)
    out = image_to_array(msg)
    np.testing.assert_array_equal(out, pixels)
    assert out.strides[0] == step
    assert np.shares_memory(out, np.frombuffer(memoryview(msg.data).cast("B"), dtype=np.uint8))


def test_big_endian_16bit_is_byte_swapped(flavour: str) -> None:
    depth = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    msg = _raw_image(flavour, height=3, width=4, encoding="16UC1", step=8,
                     data=depth.astype(">u2").tobytes(), is_bigendian=1)
    out = image_to_array(msg)
    np.testing.assert_array_equal(out, depth)
    assert out.dtype == np.dtype(np.uint16)
    assert out.dtype.isnative


def test_native_layout_is_zero_copy(flavour: str) -> None:
    frame = np.zeros((480, 640, 3), dtype=np.uint8)
    msg = array_to_image(frame, "rgb8", flavour=flavour)
    out = image_to_array(msg)
    assert np.shares_memory(out, np.frombuffer(memoryview(msg.data).cast("B"), dtype=np.uint8))


def test_to_rgb_orders_channels() -> None:
    bgr = np.array([[[1, 2, 3]]], dtype=np.uint8)
    np.testing.assert_array_equal(to_rgb(bgr, "bgr8"), [[[3, 2, 1]]])
    np.testing.assert_array_equal(to_rgb(np.array([[[1, 2, 3, 4]]], np.uint8), "bgra8"), [[[3, 2, 1]]])
    np.testing.assert_array_equal(to_rgb(np.array([[9]], np.uint8), "mono8"), [[[9, 9, 9]]])
    with pytest.raises(EncodingError, match="not an 8-bit image"):
        to_rgb(np.zeros((1, 1), np.uint16), "16UC1")


# --- bad input: one test per case, message pinned -------------------------------------------


def test_wrong_data_length(flavour: str) -> None:
    msg = _raw_image(flavour, height=2, width=2, encoding="rgb8", step=6, data=bytes(11))
    with pytest.raises(ImageLayoutError, match=r"Image.data has 11 bytes; expected step \* height = 6 \* 2 = 12"):
        image_to_array(msg)


def test_step_too_small(flavour: str) -> None:
    msg = _raw_image(flavour, height=2, width=4, encoding="rgb8", step=8, data=bytes(16))
    with pytest.raises(ImageLayoutError, match=r"Image.step=8 is smaller than width \* bytes per pixel"):
        image_to_array(msg)


def test_unknown_encoding(flavour: str) -> None:
    msg = _raw_image(flavour, height=1, width=1, encoding="yuv422", step=2, data=bytes(2))
    with pytest.raises(EncodingError, match=r"Image.encoding 'yuv422' is not supported; expected one of"):
        image_to_array(msg)


def test_empty_image(flavour: str) -> None:
    msg = _raw_image(flavour, height=0, width=4, encoding="mono8", step=4, data=b"")
    with pytest.raises(ImageLayoutError, match="Image is empty: height=0, width=4"):
        image_to_array(msg)


def test_dtype_does_not_match_encoding() -> None:
    with pytest.raises(EncodingError, match=r"array dtype float64 does not match encoding 'rgb8'; expected uint8"):
        array_to_image(np.zeros((2, 2, 3)), "rgb8")


def test_channels_do_not_match_encoding() -> None:
    with pytest.raises(EncodingError, match=r"array shape \(2, 2, 3\) does not match encoding 'rgba8'"):
        array_to_image(np.zeros((2, 2, 3), np.uint8), "rgba8")


def test_header_is_copied_from_another_flavour() -> None:
    header = make_header(5_000_000_123, "top_camera", "rosbags")
    msg = array_to_image(np.zeros((2, 3), np.uint8), "mono8", header=header, flavour="rclpy")
    assert msg.header.frame_id == "top_camera"
    assert stamp_to_ns(msg.header.stamp) == 5_000_000_123
