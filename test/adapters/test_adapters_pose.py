"""Pose adapters: SE(3) round trips (property-based) and the quaternion policy."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_adapters.errors import PoseError
from msg_adapters.flavour import make
from msg_adapters.header import make_header, stamp_to_ns
from msg_adapters.pose import (
    compose,
    matrices_to_posearray,
    matrix_to_pose,
    matrix_to_posestamped,
    pose_to_matrix,
    posearray_to_matrices,
    posestamped_to_matrix,
    quaternions_to_rotations,
    rotations_to_quaternions,
)

unit = st.floats(-1.0, 1.0, allow_nan=False)
coordinate = st.floats(-5.0, 5.0, allow_nan=False)


@st.composite
def rigid_transforms(draw: st.DrawFn, n: int) -> np.ndarray:
    q = np.array([[draw(unit) for _ in range(4)] for _ in range(n)])
    q[np.linalg.norm(q, axis=1) < 1e-3] = [0.0, 0.0, 0.0, 1.0]
    p = np.array([[draw(coordinate) for _ in range(3)] for _ in range(n)])
    return compose(p, q / np.linalg.norm(q, axis=1, keepdims=True))


@settings(max_examples=60, deadline=None)
@given(q=st.lists(unit, min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_quaternion_rotation_round_trip(q: list[float]) -> None:
    quat = np.asarray(q) / np.linalg.norm(q)
    rotation = quaternions_to_rotations(quat)
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    back = rotations_to_quaternions(rotation)
    assert back[3] >= 0
    np.testing.assert_allclose(np.abs(back @ quat), 1.0, atol=1e-9)  # same rotation (q or -q)


@pytest.mark.parametrize("flavour_name", ["rclpy", "rosbags"])
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_posearray_round_trip(flavour_name: str, data: st.DataObject, wire: Callable[[Any, str], Any]) -> None:
    matrices = data.draw(rigid_transforms(data.draw(st.integers(1, 6))))
    msg = matrices_to_posearray(matrices, frame_id="world", stamp_ns=3_000_000_001, flavour=flavour_name)
    received = wire(msg, flavour_name)
    np.testing.assert_allclose(posearray_to_matrices(received), matrices, atol=1e-12)
    assert received.header.frame_id == "world"
    assert stamp_to_ns(received.header.stamp) == 3_000_000_001


@pytest.mark.parametrize("flavour_name", ["rclpy", "rosbags"])
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_pose_and_posestamped_round_trip(flavour_name: str, data: st.DataObject,
                                         wire: Callable[[Any, str], Any]) -> None:
    matrix = data.draw(rigid_transforms(1))[0]
    np.testing.assert_allclose(pose_to_matrix(matrix_to_pose(matrix, flavour=flavour_name)), matrix, atol=1e-12)
    stamped = wire(matrix_to_posestamped(matrix, frame_id="world", flavour=flavour_name), flavour_name)
    np.testing.assert_allclose(posestamped_to_matrix(stamped), matrix, atol=1e-12)


def _pose(flavour: str, q: tuple[float, float, float, float], p: tuple[float, float, float] = (0, 0, 0)) -> Any:
    return make("geometry_msgs/msg/Pose", flavour,
                position=make("geometry_msgs/msg/Point", flavour, x=p[0], y=p[1], z=p[2]),
                orientation=make("geometry_msgs/msg/Quaternion", flavour, x=q[0], y=q[1], z=q[2], w=q[3]))


def test_near_unit_quaternion_is_normalised(flavour: str) -> None:
    m = pose_to_matrix(_pose(flavour, (0.0, 0.0, 0.0, 1.0005)))
    np.testing.assert_allclose(m, np.eye(4), atol=1e-12)


def test_nan_quaternion_is_rejected(flavour: str) -> None:
    with pytest.raises(PoseError, match=r"orientation has a NaN or infinite component"):
        pose_to_matrix(_pose(flavour, (0.0, float("nan"), 0.0, 1.0)))


def test_non_unit_quaternion_is_rejected(flavour: str) -> None:
    with pytest.raises(PoseError, match=r"orientation has norm 2; expected a unit quaternion"):
        pose_to_matrix(_pose(flavour, (0.0, 0.0, 0.0, 2.0)))


def test_a_bad_quaternion_is_named_by_its_index_or_its_name() -> None:
    from msg_adapters.pose import quaternions_to_rotations

    q = np.tile([0.0, 0.0, 0.0, 1.0], (2, 3, 1))
    q[1, 0] = 0.0  # flat index 3
    with pytest.raises(PoseError, match=r"^plan\[3\]\.orientation has norm 0"):
        quaternions_to_rotations(q, what="plan")
    names = [f"frame {f} ({arm} arm)" for arm in ("left", "right") for f in (7, 8, 9)]
    with pytest.raises(PoseError, match=r"^plan frame 7 \(right arm\): orientation has norm 0"):
        quaternions_to_rotations(q, what="plan", names=names)
    with pytest.raises(ValueError, match="2 names for 6 quaternions"):
        quaternions_to_rotations(q, names=names[:2])



def test_a_bad_position_is_named_by_its_index_or_its_name() -> None:
    from msg_adapters.pose import compose

    p = np.zeros((2, 3))
    p[1, 2] = np.inf
    q = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    with pytest.raises(PoseError, match=r"^plan\[1\]\.position has a NaN or infinite component \[0\.0, 0\.0, inf\]"):
        compose(p, q, what="plan")
    with pytest.raises(PoseError, match=r"^plan pose 1: position has a NaN"):
        compose(p, q, what="plan", names=["pose 0", "pose 1"])
    with pytest.raises(ValueError, match="1 names for 2 positions"):
        compose(p, q, names=["pose 0"])

def test_tolerance_is_a_parameter(flavour: str) -> None:
    pose = _pose(flavour, (0.0, 0.0, 0.0, 1.05))
    with pytest.raises(PoseError, match="norm 1.05"):
        pose_to_matrix(pose)
    np.testing.assert_allclose(pose_to_matrix(pose, norm_tolerance=0.1), np.eye(4), atol=1e-12)


def test_infinite_position_is_rejected(flavour: str) -> None:
    with pytest.raises(PoseError, match="position has a NaN or infinite component"):
        pose_to_matrix(_pose(flavour, (0.0, 0.0, 0.0, 1.0), (float("inf"), 0.0, 0.0)))


def test_empty_posearray_is_rejected(flavour: str) -> None:
    msg = make("geometry_msgs/msg/PoseArray", flavour, header=make_header(0, "world", flavour), poses=[])
    with pytest.raises(PoseError, match="PoseArray.poses is empty"):
        posearray_to_matrices(msg)
    assert posearray_to_matrices(msg, allow_empty=True).shape == (0, 4, 4)


def test_bad_pose_in_array_is_named(flavour: str) -> None:
    good = _pose(flavour, (0.0, 0.0, 0.0, 1.0))
    msg = make("geometry_msgs/msg/PoseArray", flavour, header=make_header(0, "world", flavour),
               poses=[good, good, _pose(flavour, (0.0, 0.0, 0.0, 0.0))])
    with pytest.raises(PoseError, match=r"PoseArray.poses\[2\].orientation has norm 0"):
        posearray_to_matrices(msg)


def test_non_rigid_matrix_is_rejected() -> None:
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    with pytest.raises(PoseError, match="rotation block is not orthonormal with det"):
        matrix_to_pose(scaled)
    mirrored = np.diag([-1.0, 1.0, 1.0, 1.0])
    with pytest.raises(PoseError, match="not orthonormal with det"):
        matrix_to_pose(mirrored)
    bottom = np.eye(4)
    bottom[3, 0] = 0.5
    with pytest.raises(PoseError, match=r"last row must be \[0, 0, 0, 1\]"):
        matrix_to_pose(bottom)
    with pytest.raises(PoseError, match=r"expected shape \(N, 4, 4\), got \(4, 4\)"):
        matrices_to_posearray(np.eye(4))


def test_compose_names_positions_of_the_wrong_shape() -> None:
    from msg_adapters.pose import compose

    with pytest.raises(PoseError, match=r"positions of shape \(2, 2\); expected \(\.\.\., 3\)"):
        compose(np.zeros((2, 2)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    with pytest.raises(PoseError, match=r"\(3,\) positions for \(2,\) quaternions"):
        compose(np.zeros((3, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
