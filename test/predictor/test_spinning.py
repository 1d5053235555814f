"""`SpinThread.stop` and `stop_executor`: no callback meets a shut-down executor or node."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import String

from dreamx_phi_ros.predictor.spinning import SpinThread, stop_executor


@pytest.fixture
def context() -> Iterator[Context]:
    """A private context on the suite's domain (test/conftest.py sets the ROS environment)."""
    context = Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


class Blocker(Node):
    """A subscription whose callback runs until ``release`` is set."""

    def __init__(self, context: Context) -> None:
        super().__init__("spinning_test", context=context)
        self.release = threading.Event()
        self.started = threading.Event()
        self.done: list[str] = []
        self.create_subscription(String, "spinning_test", self._callback, 10)
        self.publisher = self.create_publisher(String, "spinning_test", 10)

    def _callback(self, msg: String) -> None:
        self.started.set()
        self.release.wait(timeout=10.0)
        self.done.append(msg.data)

    def publish_until_started(self) -> None:
        deadline = time.monotonic() + 10.0
        while not self.started.wait(timeout=0.05):
            if time.monotonic() > deadline:
                raise TimeoutError("the subscription callback never ran")
            self.publisher.publish(String(data="x"))


def failed_handlers(executor: MultiThreadedExecutor) -> list[BaseException]:
    """Exceptions of the handlers the executor ran: what rclpy prints as 'never retrieved'."""
    return [e for t in executor._futures if t.done() and (e := t.exception()) is not None]


def spin_until_started(context: Context) -> tuple[Blocker, MultiThreadedExecutor, SpinThread]:
    """A Blocker spun by a SpinThread, returned once its callback runs."""
    node = Blocker(context)
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    executor.add_node(node)
    spinner = SpinThread(executor).start()
    node.publish_until_started()
    return node, executor, spinner


def test_stop_returns_after_the_running_callback(context: Context) -> None:
    node, executor, spinner = spin_until_started(context)
    threading.Timer(0.3, node.release.set).start()
    assert spinner.stop(timeout_s=10.0)
    assert node.done == ["x"]
    assert not spinner.is_alive()
    assert failed_handlers(executor) == []
    node.destroy_node()


def test_stop_reports_a_callback_past_the_deadline(context: Context) -> None:
    node, _, spinner = spin_until_started(context)
    try:
        assert not spinner.stop(timeout_s=0.2)
        assert node.done == []
    finally:
        node.release.set()
    deadline = time.monotonic() + 10.0
    while not node.done and time.monotonic() < deadline:
        time.sleep(0.01)
    assert node.done == ["x"]
    node.destroy_node()


def test_stop_executor_after_spin_waits_then_shuts_down(context: Context) -> None:
    """A multi-threaded spin ends on a context shutdown while a callback runs on in its pool."""
    node = Blocker(context)
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    node.publish_until_started()
    rclpy.try_shutdown(context=context)
    spin.join(timeout=10.0)
    assert not spin.is_alive()
    threading.Timer(0.3, node.release.set).start()
    assert stop_executor(executor, timeout_s=10.0)
    assert node.done == ["x"]
    node.destroy_node()
