"""`stop_executor` waits for the callbacks an executor already began before nodes are destroyed."""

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

from dreamx_phi_ros.predictor.stopping import stop_executor


@pytest.fixture
def context() -> Iterator[Context]:
    """A private context on the suite's domain (test/conftest.py sets the ROS environment)."""
    context = Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def _spin_until_callback(context: Context, release: threading.Event
                         ) -> tuple[MultiThreadedExecutor, threading.Thread, Node, list[str]]:
    """A node whose subscription callback blocks on ``release``; returns once it is running."""
    node = Node("stopping_test", context=context)
    events: list[str] = []
    started = threading.Event()

    def callback(msg: String) -> None:
        started.set()
        release.wait(timeout=10.0)
        events.append("callback done")

    node.create_subscription(String, "stopping_test", callback, 10)
    publisher = node.create_publisher(String, "stopping_test", 10)
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    deadline = time.monotonic() + 10.0
    while not started.wait(timeout=0.05):
        if time.monotonic() > deadline:
            raise TimeoutError("the subscription callback never ran")
        publisher.publish(String(data="x"))
    return executor, spinner, node, events


def test_stop_executor_returns_after_the_running_callback(context: Context) -> None:
    release = threading.Event()
    executor, spinner, node, events = _spin_until_callback(context, release)
    threading.Timer(0.3, release.set).start()
    assert stop_executor(executor, spinner=spinner, timeout_s=10.0)
    assert events == ["callback done"]
    assert not spinner.is_alive()
    node.destroy_node()


def test_stop_executor_reports_a_callback_past_the_deadline(context: Context) -> None:
    release = threading.Event()
    executor, spinner, node, events = _spin_until_callback(context, release)
    try:
        assert not stop_executor(executor, spinner=spinner, timeout_s=0.2)
        assert events == []
    finally:
        release.set()
    assert stop_executor(executor, spinner=spinner, timeout_s=10.0)
    assert events == ["callback done"]
    node.destroy_node()
