"""`output.ImageWriter`: one message filled in place, its bytes those of the frame it was given."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image

from dreamx_phi_ros.predictor import output


def test_a_refilled_message_reuses_its_buffer_and_serialises_each_frame() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 4, 5, 3), dtype=np.uint8)
    writer = output.ImageWriter()
    sent = []
    for k, frame in enumerate(frames):
        msg = writer.fill(frame, 1_000_000_007 + k, "cam")
        if k == 0:
            buffer = msg.data
        assert msg.data is buffer  # the same buffer, filled again
        sent.append(serialize_message(msg))  # what a publisher copies out
    for k, data in enumerate(sent):
        back = deserialize_message(data, Image)
        assert (back.height, back.width, back.step, back.encoding) == (4, 5, 15, "rgb8")
        assert output.stamp_ns_of(back) == 1_000_000_007 + k
        assert back.header.frame_id == "cam"
        assert np.array_equal(np.frombuffer(bytes(back.data), np.uint8).reshape(4, 5, 3),
                              frames[k])


def test_a_new_size_gets_a_new_buffer_and_a_filmstrip_stacks_the_frames() -> None:
    frames = np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(2, 3, 4, 3)
    writer = output.ImageWriter()
    writer.fill(frames[0], 0, "cam")
    strip = writer.fill_filmstrip(frames, 5, "cam")
    assert (strip.height, strip.width, len(strip.data)) == (6, 4, frames.size)
    assert np.array_equal(output.filmstrip_frames(strip, 2), frames)
    assert output.stamp_ns_of(strip) == 5


@pytest.mark.parametrize("frame", [np.zeros((4, 5, 4), np.uint8), np.zeros((4, 5, 3), np.float32),
                                   np.zeros((4, 15), np.uint8)])
def test_a_frame_that_is_not_rgb8_is_refused_by_name(frame: np.ndarray) -> None:
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        output.ImageWriter().fill(frame, 0, "cam")
