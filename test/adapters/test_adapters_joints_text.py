"""JointTrajectory / JointState / String adapters: round trips and bad input."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_adapters.errors import InstructionError, JointError
from msg_adapters.flavour import float64_sequence, make
from msg_adapters.header import make_header, ns_to_duration
from msg_adapters.joints import (
    arrays_to_jointtrajectory,
    dict_to_jointstate,
    jointstate_to_dict,
    jointtrajectory_to_arrays,
)
from msg_adapters.text import instruction_to_string, string_to_instruction


@pytest.mark.parametrize("flavour_name", ["rclpy", "rosbags"])
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_jointtrajectory_round_trip(flavour_name: str, data: st.DataObject,
                                    wire: Callable[[Any, str], Any]) -> None:
    n = data.draw(st.integers(1, 20))
    positions = np.array(data.draw(st.lists(st.lists(st.floats(0, 1), min_size=2, max_size=2),
                                            min_size=n, max_size=n)))
    period = data.draw(st.sampled_from([0.05, 0.1, 1 / 15]))
    times = np.arange(n) * period
    msg = wire(arrays_to_jointtrajectory(["left", "right"], positions, times, frame_id="world",
                                         flavour=flavour_name), flavour_name)
    names, out, t = jointtrajectory_to_arrays(msg, expected_names=["right", "left"], bounds=(0.0, 1.0))
    assert names == ["left", "right"]
    np.testing.assert_array_equal(out, positions)
    np.testing.assert_allclose(t, times, atol=1e-9)


def test_jointstate_round_trip(flavour: str, wire: Callable[[Any, str], Any]) -> None:
    msg = wire(dict_to_jointstate({"left": 0.25, "right": 1.0}, stamp_ns=7, flavour=flavour), flavour)
    assert jointstate_to_dict(msg, expected_names=["left", "right"], bounds=(0, 1)) == {"left": 0.25, "right": 1.0}


def _trajectory(flavour: str, names: list[str], rows: list[list[float]], times_ns: list[int]) -> Any:
    empty = float64_sequence([], flavour)
    points = [make("trajectory_msgs/msg/JointTrajectoryPoint", flavour,
                   positions=float64_sequence(r, flavour), velocities=empty, accelerations=empty,
                   effort=empty, time_from_start=ns_to_duration(t, flavour))
              for r, t in zip(rows, times_ns, strict=True)]
    return make("trajectory_msgs/msg/JointTrajectory", flavour, header=make_header(0, "", flavour),
                joint_names=names, points=points)


def test_mismatched_joint_names(flavour: str) -> None:
    msg = _trajectory(flavour, ["left", "middle"], [[0.0, 0.0]], [0])
    with pytest.raises(JointError, match=r"joint names \['left', 'middle'\] do not match the expected names \['left', 'right'\]"):
        jointtrajectory_to_arrays(msg, expected_names=["left", "right"])


def test_duplicate_joint_names(flavour: str) -> None:
    msg = _trajectory(flavour, ["left", "left"], [[0.0, 0.0]], [0])
    with pytest.raises(JointError, match=r"joint names \['left'\] appear more than once"):
        jointtrajectory_to_arrays(msg)


def test_point_with_wrong_number_of_positions(flavour: str) -> None:
    msg = _trajectory(flavour, ["left", "right"], [[0.0, 0.0], [0.5]], [0, 100])
    with pytest.raises(JointError, match=r"points\[1\].positions has 1 values; expected 2"):
        jointtrajectory_to_arrays(msg)


def test_time_from_start_must_increase(flavour: str) -> None:
    msg = _trajectory(flavour, ["left", "right"], [[0.0, 0.0], [0.1, 0.1]], [100, 100])
    with pytest.raises(JointError, match=r"points\[1\].time_from_start = 1e-07 s does not increase"):
        jointtrajectory_to_arrays(msg)


def test_gripper_out_of_range(flavour: str) -> None:
    msg = _trajectory(flavour, ["left", "right"], [[0.0, 1.5]], [0])
    with pytest.raises(JointError, match=r"position of joint 'right' is 1.5; expected within \[0.0, 1.0\]"):
        jointtrajectory_to_arrays(msg, bounds=(0.0, 1.0))


def test_empty_trajectory(flavour: str) -> None:
    with pytest.raises(JointError, match="JointTrajectory.points is empty"):
        jointtrajectory_to_arrays(_trajectory(flavour, ["left"], [], []))


def test_jointstate_length_mismatch(flavour: str) -> None:
    empty = float64_sequence([], flavour)
    msg = make("sensor_msgs/msg/JointState", flavour, header=make_header(0, "", flavour), name=["left", "right"],
               position=float64_sequence([0.5], flavour), velocity=empty, effort=empty)
    with pytest.raises(JointError, match=r"JointState.position has 1 values; expected 2"):
        jointstate_to_dict(msg)


def test_instruction_round_trip(flavour: str, wire: Callable[[Any, str], Any]) -> None:
    msg = wire(instruction_to_string("  transfer the cube  ", flavour=flavour), flavour)
    assert string_to_instruction(msg) == "transfer the cube"


@pytest.mark.parametrize("text", ["", "   \n\t"])
def test_empty_instruction(flavour: str, text: str) -> None:
    msg = make("std_msgs/msg/String", flavour, data=text)
    with pytest.raises(InstructionError, match="instruction is empty"):
        string_to_instruction(msg)


def test_over_long_instruction(flavour: str) -> None:
    msg = make("std_msgs/msg/String", flavour, data="x" * 600)
    with pytest.raises(InstructionError, match="instruction has 600 characters; expected at most 512"):
        string_to_instruction(msg)


def test_times_that_a_message_cannot_hold_are_named(flavour: str) -> None:
    from msg_adapters.header import TimeError, ns_to_time
    from msg_adapters.joints import arrays_to_jointtrajectory

    with pytest.raises(JointError, match="times_s must be finite"):
        arrays_to_jointtrajectory(["left"], np.zeros((2, 1)), [0.0, np.nan], flavour=flavour)
    with pytest.raises(TimeError, match="beyond the int32 seconds of a ROS duration"):
        arrays_to_jointtrajectory(["left"], np.zeros((2, 1)), [0.0, 3e9], flavour=flavour)
    with pytest.raises(TimeError, match="beyond the int32 seconds of a ROS time"):
        ns_to_time(2**31 * 10**9, flavour)
    with pytest.raises(TimeError, match=">= 0 ns"):
        ns_to_time(-1, flavour)
    assert ns_to_time((2**31 - 1) * 10**9, flavour).sec == 2**31 - 1
