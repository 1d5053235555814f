"""The live node publishes the topic contract with increasing simulation-time stamps."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from typing import Any

import pytest

from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.live import LiveSim
from msg_adapters.header import stamp_to_ns


def test_live_core_rolls_over_episodes_with_increasing_stamps() -> None:
    scene = SceneConfig(episode_duration=0.4)
    record = RecordConfig(record_every=5)
    with LiveSim(scene, RenderConfig(cameras=("angle",), height=32, width=48), record,
                 BagConfig(), seed=2, flavour="rosbags") as sim:
        stamps = []
        for _ in range(12):
            batch = dict(sim.tick())
            stamps.append(stamp_to_ns(batch["observation/left_ee"].header.stamp))
        assert [e.seed for e in sim.finished] == [2, 3]
    assert all(b > a for a, b in itertools.pairwise(stamps))


@pytest.fixture
def ros() -> Iterator[Any]:
    rclpy = pytest.importorskip("rclpy")
    rclpy.init(args=["--ros-args", "-p", "height:=32", "-p", "width:=48", "-p", "rate:=4.0",
                     "-p", "cameras:=['angle']"])
    try:
        yield rclpy
    finally:
        rclpy.shutdown()


def test_node_publishes_contract(ros: Any) -> None:
    from geometry_msgs.msg import PoseArray, PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from dreamx_phi_ros.sim.node import make_node

    node = make_node()
    listener = ros.create_node("sim_test_listener")
    got: dict[str, list[Any]] = {}
    wanted = {"observation/angle/image/compressed": CompressedImage,
              "observation/angle/mask": Image, "observation/angle/camera_info": CameraInfo,
              "observation/right_ee": PoseStamped, "plan/left": PoseArray,
              "plan/gripper": JointTrajectory, "/clock": Clock}
    for topic, kind in wanted.items():
        listener.create_subscription(kind, topic, lambda m, t=topic: got.setdefault(t, [])
                                     .append(m), 10)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    listener.create_subscription(String, "instruction",
                                 lambda m: got.setdefault("instruction", []).append(m), latched)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(listener)
    deadline = time.monotonic() + 20.0
    try:
        while time.monotonic() < deadline and (
                len(got) < len(wanted) + 1 or min(len(v) for v in got.values()) < 3):
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        node.destroy_node()
        listener.destroy_node()
    assert set(got) == {*wanted, "instruction"}
    stamps = [stamp_to_ns(m.header.stamp) for m in got["observation/right_ee"]]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert len(got["plan/left"][-1].poses) == 17
    assert "cube" in got["instruction"][0].data
    assert got["observation/angle/mask"][-1].encoding == "mono8"


def test_node_runs_with_sim_time_and_an_integer_rate() -> None:
    rclpy = pytest.importorskip("rclpy")
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor

    from dreamx_phi_ros.sim.node import make_node

    # use_sim_time: the node's clock follows the /clock it publishes itself, so its timer must
    # not run on that clock; rate:=4 is an integer for a float parameter
    rclpy.init(args=["--ros-args", "-p", "height:=32", "-p", "width:=48", "-p", "rate:=4",
                     "-p", "cameras:=['angle']", "-p", "use_sim_time:=true"])
    try:
        node = make_node()
        listener = rclpy.create_node("sim_time_listener")
        got: list[Any] = []
        listener.create_subscription(PoseStamped, "observation/right_ee", got.append, 10)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.add_node(listener)
        deadline = time.monotonic() + 20.0
        try:
            while time.monotonic() < deadline and len(got) < 3:
                executor.spin_once(timeout_sec=0.05)
        finally:
            executor.shutdown()
            node.destroy_node()
            listener.destroy_node()
    finally:
        rclpy.shutdown()
    assert len(got) >= 3


def test_a_negative_seed_is_refused_by_name() -> None:
    rclpy = pytest.importorskip("rclpy")
    from dreamx_phi_ros.sim.errors import SimError
    from dreamx_phi_ros.sim.node import make_node

    rclpy.init(args=["--ros-args", "-p", "seed:=-10000", "-p", "variant:=randomised",
                     "-p", "cameras:=['angle']"])
    try:
        with pytest.raises(SimError, match=r"seed=-10000 is not valid; expected >= 0"):
            make_node()
    finally:
        rclpy.shutdown()
