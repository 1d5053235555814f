"""Helpers for predictor tests: plan and image messages, and a small ROS 2 graph harness."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Pose, PoseArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Header, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from dreamx_phi_ros.predictor import output
from dreamx_phi_ros.predictor.node import instruction_qos, qos_profile
from dreamx_phi_ros.predictor.output import make_time
from dreamx_phi_ros.predictor.spinning import SpinThread

PERIOD_S = 0.1


def pose_array(stamp_ns: int, xs: list[float], frame_id: str = "world") -> PoseArray:
    msg = PoseArray(header=Header(stamp=make_time(stamp_ns), frame_id=frame_id))
    for x in xs:
        pose = Pose()
        pose.position.x = float(x)
        pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def trajectory(stamp_ns: int, horizon: int, period_s: float = PERIOD_S,
               names: tuple[str, ...] = ("left", "right"), value: float = 0.5) -> JointTrajectory:
    msg = JointTrajectory(header=Header(stamp=make_time(stamp_ns)), joint_names=list(names))
    for k in range(horizon):
        t = k * period_s
        sec = int(t)
        msg.points.append(JointTrajectoryPoint(
            positions=[value] * len(names),
            time_from_start=Duration(sec=sec, nanosec=round((t - sec) * 1e9))))
    return msg


def rgb_message(stamp_ns: int, value: int, height: int = 24, width: int = 32,
                encoding: str = "rgb8", frame_id: str = "top_optical") -> Image:
    channels = 1 if encoding == "mono8" else 3
    msg = Image(header=Header(stamp=make_time(stamp_ns), frame_id=frame_id), height=height,
                width=width, encoding=encoding, step=width * channels)
    msg.data = np.full((height, width, channels), value, np.uint8).tobytes()
    return msg


def wait_for(condition: Callable[[], bool], timeout_s: float = 10.0,
             what: str | Callable[[], str] = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            text = what() if callable(what) else what
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {text}")
        time.sleep(0.005)


@contextmanager
def ros_graph(*nodes_factories: Callable[[Context], Node]) -> Iterator[list[Any]]:
    """A private rclpy context with the given nodes spun by one single-threaded executor."""
    context = Context()
    rclpy.init(context=context)
    nodes: list[Any] = []
    executor = SingleThreadedExecutor(context=context)  # as `ros2 run` spins the node
    spinner = SpinThread(executor, name="test-graph")
    try:
        for factory in nodes_factories:
            node = factory(context)
            nodes.append(node)
            executor.add_node(node)
        spinner.start()
        yield nodes
    finally:
        # Stop the predictor taking plans and let a rollout in progress end first, then every
        # other callback (dreamx_phi_ros.predictor.spinning): destroying a node whose handles a
        # callback still holds can fail or block.
        for node in nodes:
            if hasattr(node, "close"):
                node.close()
        if not spinner.stop(timeout_s=10.0):
            rclpy.try_shutdown(context=context)
            raise RuntimeError("the test graph's executor or a callback was still running 10 s "
                               "after the stop")
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


class Probe(Node):
    """Plays camera, instructor and planner; records everything the predictor publishes."""

    def __init__(self, context: Context) -> None:
        super().__init__("probe", context=context)
        self.lock = threading.Lock()
        self.frames: list[Image] = []
        self.strips: list[Image] = []
        self.rollouts: list[DiagnosticStatus] = []
        self.diagnostics: list[DiagnosticArray] = []
        out = qos_profile("reliable", 500)
        self.create_subscription(Image, "prediction/image", self._keep(self.frames), out)
        self.create_subscription(Image, "prediction/filmstrip", self._keep(self.strips), out)
        self.create_subscription(DiagnosticStatus, "prediction/rollout",
                                 self._keep(self.rollouts), out)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._keep(self.diagnostics), 10)
        self.camera = self.create_publisher(Image, "observation/image", qos_profile("reliable", 5))
        self.instruction = self.create_publisher(String, "instruction", instruction_qos())
        plan = qos_profile("reliable", 64)
        self.left = self.create_publisher(PoseArray, "plan/left", plan)
        self.right = self.create_publisher(PoseArray, "plan/right", plan)
        self.gripper = self.create_publisher(JointTrajectory, "plan/gripper", plan)

    def _keep(self, into: list[Any]) -> Any:
        def callback(msg: Any) -> None:
            with self.lock:
                into.append(msg)
        return callback

    def send_plan(self, stamp_ns: int, xs: list[float], **kwargs: Any) -> None:
        self.left.publish(pose_array(stamp_ns, xs, **kwargs))
        self.right.publish(pose_array(stamp_ns, [0.0] * len(xs), **kwargs))
        self.gripper.publish(trajectory(stamp_ns, len(xs)))

    def completed(self) -> list[dict[str, str]]:
        with self.lock:
            return [output.status_values(s) for s in self.rollouts if s.message == "complete"]

    def dropped(self) -> list[str]:
        with self.lock:
            return [s.message for s in self.rollouts if s.message.startswith("dropped")]


def connect(probe: Probe) -> None:
    wait_for(lambda: probe.left.get_subscription_count() > 0
             and probe.gripper.get_subscription_count() > 0
             and probe.camera.get_subscription_count() > 0
             and probe.count_publishers("prediction/rollout") > 0, what="discovery")
