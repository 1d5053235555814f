"""PredictorClient against a running predictor node (real graph, separate participants)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from predictor_doubles import EncodingPredictor
from predictor_graph import rgb_message, ros_graph, wait_for
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from dreamx_phi_ros.predictor.client import (
    PlanDroppedError,
    PlanRequest,
    PredictorClient,
    PredictorError,
    PredictorTimeoutError,
    closest_to_goal,
)
from dreamx_phi_ros.predictor.node import PredictorNode, qos_profile


def plan(x: float, horizon: int = 4, stamp_ns: int | None = 1_000,
         period_s: float | None = None) -> PlanRequest:
    poses = np.tile(np.eye(4), (horizon, 1, 1))
    poses[:, 0, 3] = x
    return PlanRequest(poses={"left": poses, "right": np.tile(np.eye(4), (horizon, 1, 1))},
                       grippers={"left": np.full(horizon, 0.5), "right": np.zeros(horizon)},
                       stamp_ns=stamp_ns, period_s=period_s)


def test_client_predicts_one_and_many_plans_and_reports_drops() -> None:
    from types import SimpleNamespace

    from model.config import TrainedOnConfig

    # A model of frames 0.2 s apart: plans without a period_s take the node's, not 0.1 s.
    predictor = EncodingPredictor(max_frames=6, delay_s=0.3)
    predictor.config = SimpleNamespace(trained_on=TrainedOnConfig(frame_period_s=0.2))  # type: ignore[attr-defined]

    def node_factory(context: Context) -> PredictorNode:
        # A long part timeout: on a loaded CPU a plan's last part can arrive more than the
        # default 0.5 s after its first, and this test asks about invalid plans, not partial ones.
        return PredictorNode(predictor=predictor, context=context, parameter_overrides=[
            Parameter("image_qos", value="reliable"), Parameter("warmup", value=False),
            Parameter("plan_timeout", value=5.0)])

    def camera_factory(context: Context) -> Node:
        return Node("camera", context=context)

    with ros_graph(node_factory, camera_factory) as (node, camera), PredictorClient(
        timeout_s=20.0
    ) as client:
        publisher = camera.create_publisher(Image, "observation/image", qos_profile("reliable", 5))
        client.wait_for_predictor(arms=("left", "right"))
        info = client.info
        assert info is not None
        assert info["plan_period_s"] == pytest.approx(0.2)
        assert (info["max_frames"], info["image_size"]) == (6, [12, 16])
        assert info["arms"] == ["left", "right"]
        wait_for(lambda: publisher.get_subscription_count() > 0, what="camera discovery")
        publisher.publish(rgb_message(1_000, 40))
        wait_for(lambda: node.counters.get("images_received") == 1, what="the image")
        client.set_instruction("stack the blocks")

        rollout = client.predict(plan(0.02))
        assert rollout.frames.shape == (4, 12, 16, 3)
        assert rollout.frames[:, 0, 0, 0].tolist() == [0, 1, 2, 3]
        assert rollout.frames[0, 0, 0, 1] == 2
        assert rollout.frames[0, 0, 0, 2] == 40
        assert rollout.stamps_ns == [1_000 + k * 200_000_000 for k in range(4)]
        assert rollout.frame_id == "top_optical"

        # Candidates from one observation share a stamp: the client separates them by 1 ns.
        rollouts = client.predict_many([plan(0.01 * i, stamp_ns=2_000) for i in range(1, 5)])
        assert [r.plan_stamp_ns for r in rollouts] == [2_000, 2_001, 2_002, 2_003]
        assert [int(r.frames[0, 0, 0, 1]) for r in rollouts] == [1, 2, 3, 4]
        assert sum(int(r.info["batch_size"]) for r in rollouts) >= 4
        assert predictor.instructions[-1] == "stack the blocks"
        # Green of every frame is the left arm's x in cm: the goal (green 3) picks plan 3.
        goal = np.zeros((48, 64, 3), np.uint8)
        goal[..., 1] = 3
        goal[..., 2] = 40
        goal[..., 0] = 3
        assert closest_to_goal(rollouts, goal) == 2

        with pytest.raises(PlanDroppedError, match="too_long") as caught:
            client.predict(plan(0.0, horizon=9))
        assert caught.value.reason == "invalid_too_long"
        # One dropped candidate of several: the served ones still come back, on the error.
        with pytest.raises(PlanDroppedError, match="too_long") as caught:
            client.predict_many([plan(0.01, stamp_ns=3_000), plan(0.0, horizon=9, stamp_ns=3_000),
                                 plan(0.03, stamp_ns=3_000)])
        assert caught.value.index == 1
        assert sorted(caught.value.served) == [0, 2]
        assert [int(caught.value.served[k].frames[0, 0, 0, 1]) for k in (0, 2)] == [1, 3]
        # An explicit period other than the node's is refused by the node, by name.
        with pytest.raises(PlanDroppedError, match="bad_period"):
            client.predict(plan(0.0, stamp_ns=5_000, period_s=0.1))


def test_a_timed_out_stamp_is_never_sent_again_so_its_late_rollout_answers_nothing() -> None:
    predictor = EncodingPredictor(max_frames=6, delay_s=0.6)

    def node_factory(context: Context) -> PredictorNode:
        return PredictorNode(predictor=predictor, context=context, parameter_overrides=[
            Parameter("image_qos", value="reliable"), Parameter("warmup", value=False),
            Parameter("plan_timeout", value=5.0), Parameter("default_instruction", value="x")])

    def camera_factory(context: Context) -> Node:
        return Node("camera", context=context)

    with ros_graph(node_factory, camera_factory) as (node, camera), PredictorClient(
        timeout_s=20.0
    ) as client:
        publisher = camera.create_publisher(Image, "observation/image", qos_profile("reliable", 5))
        client.wait_for_predictor(arms=("left", "right"))
        wait_for(lambda: publisher.get_subscription_count() > 0, what="camera discovery")
        publisher.publish(rgb_message(1_000, 40))
        wait_for(lambda: node.counters.get("images_received") == 1, what="the image")
        with pytest.raises(PredictorTimeoutError, match=r"no rollout for plans \[5000\]"):
            client.predict(plan(0.11, stamp_ns=5_000), timeout_s=0.2)
        # Asked again for the same observation time while the first plan's rollout is still on
        # its way: the new plan gets the next free stamp and its own rollout (green = x in cm).
        rollout = client.predict(plan(0.22, stamp_ns=5_000))
        assert rollout.plan_stamp_ns == 5_001
        assert int(rollout.frames[0, 0, 0, 1]) == 22
        wait_for(lambda: node.counters.get("rollouts_served") == 2, what="both rollouts")


def test_client_times_out_without_a_predictor() -> None:
    with PredictorClient(namespace="/nobody_here") as client:
        with pytest.raises(PredictorTimeoutError, match="no predictor node found"):
            client.wait_for_predictor(timeout_s=0.3)
        assert client.info is None
        with pytest.raises(PredictorError, match="no /nobody_here/prediction/info has arrived"):
            client.predict(plan(0.0), timeout_s=0.3)
        with pytest.raises(PredictorTimeoutError, match="no rollout for plans"):
            client.predict(plan(0.0, period_s=0.1), timeout_s=0.3)


def test_client_names_a_predictor_without_its_info() -> None:
    """A node with the predictor's topics but no prediction/info: the wait says so."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from geometry_msgs.msg import PoseArray
    from trajectory_msgs.msg import JointTrajectory

    def mute_factory(context: Context) -> Node:
        node = Node("mute_predictor", namespace="/mute", context=context)
        qos = qos_profile("reliable", 8)
        node.create_subscription(PoseArray, "plan/left", lambda _: None, qos)
        node.create_subscription(JointTrajectory, "plan/gripper", lambda _: None, qos)
        node.create_publisher(Image, "prediction/filmstrip", qos)
        node.create_publisher(DiagnosticStatus, "prediction/rollout", qos)
        return node

    with ros_graph(mute_factory), PredictorClient(namespace="/mute") as client, pytest.raises(
        PredictorTimeoutError, match="published no /mute/prediction/info"
    ):
        client.wait_for_predictor(timeout_s=3.0)


def test_plan_request_is_validated() -> None:
    with pytest.raises(PredictorError, match="expected the same arms"):
        PlanRequest(poses={"left": np.tile(np.eye(4), (3, 1, 1))}, grippers={})
    with pytest.raises(PredictorError, match=r"arm 'right': poses \(2, 4, 4\), grippers \(2,\); "
                                             r"expected \(T, 4, 4\) and \(T,\).* same T"):
        PlanRequest(poses={"left": np.tile(np.eye(4), (3, 1, 1)),
                           "right": np.tile(np.eye(4), (2, 1, 1))},
                    grippers={"left": np.zeros(3), "right": np.zeros(2)})
    with pytest.raises(PredictorError, match="period_s=0.0: expected a finite number of seconds"):
        plan(0.0, period_s=0.0)
    with pytest.raises(PredictorError, match="period_s=inf: expected a finite"):
        plan(0.0, period_s=float("inf"))
    with pytest.raises(PredictorError, match="period_s='0.1': expected a finite"):
        plan(0.0, period_s="0.1")  # type: ignore[arg-type]
    with pytest.raises(PredictorError, match="stamp_ns=300000000.00000006: expected an integer"):
        plan(0.0, stamp_ns=3 * 0.1 * 1e9)  # type: ignore[arg-type]
    with pytest.raises(PredictorError, match="stamp_ns=-1: expected an integer"):
        plan(0.0, stamp_ns=-1)
    assert plan(0.0, stamp_ns=np.int64(5)).stamp_ns == 5
    nan = np.tile(np.eye(4), (3, 1, 1))
    nan[1, 0, 3] = np.nan
    with pytest.raises(PredictorError, match="arm 'left': NaN or infinite"):
        PlanRequest(poses={"left": nan}, grippers={"left": np.zeros(3)})
    with pytest.raises(PredictorError, match="arm 'left' poses: not a numeric array"):
        PlanRequest(poses={"left": [[1.0], [1.0, 2.0]]},  # type: ignore[dict-item]
                    grippers={"left": np.zeros(3)})
    with pytest.raises(PredictorError, match=r"arm 'left': poses \(\), grippers"):
        PlanRequest(poses={"left": 5.0}, grippers={"left": np.zeros(3)})  # type: ignore[dict-item]


def test_a_bad_plan_sends_nothing_and_a_bad_name_leaves_no_context() -> None:
    from rclpy.context import Context

    bent = np.tile(np.eye(4), (3, 1, 1))
    bent[2, 0, 0] = 2.0  # finite, but not a rotation: refused when its message is built
    with PredictorClient() as client:
        sent: list[object] = []
        for publisher in (*client._arm_pubs.values(), client._gripper_pub):
            publisher.publish = sent.append  # type: ignore[method-assign]
        bad = PlanRequest(poses={"left": bent}, grippers={"left": np.zeros(3)}, period_s=0.1)
        with pytest.raises(PredictorError, match=r"plan \d+: .*orientation|plan \d+: .*rotation"):
            client.predict_many([plan(0.0, period_s=0.1), bad], timeout_s=0.1)
        assert sent == []  # not even the good plan's parts: nothing half sent
        assert client._waiters == {}
    contexts: list[Context] = []
    real = Context

    def recorded() -> Context:
        contexts.append(real())
        return contexts[-1]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("dreamx_phi_ros.predictor.client.Context", recorded)
        with pytest.raises(PredictorError, match="predictor-client"):
            PredictorClient(node_name="predictor-client")
    assert not contexts[0].ok()


def test_a_client_stops_spinning_before_its_executor_shuts_down(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """An executor's shutdown destroys its guard condition, so shutting it down while a thread
    spins it can break that thread (dreamx_phi_ros.predictor.spinning): close() stops the
    spinning first, also while messages arrive."""
    import threading

    from diagnostic_msgs.msg import DiagnosticStatus

    broken: list[str] = []
    monkeypatch.setattr(threading, "excepthook",
                        lambda args: broken.append(f"{args.thread}: {args.exc_value!r}"))

    def chatter_factory(context: Context) -> Node:
        node = Node("chatter", namespace="/busy", context=context)
        publisher = node.create_publisher(DiagnosticStatus, "prediction/rollout",
                                          qos_profile("reliable", 256))
        node.create_timer(0.002, lambda: publisher.publish(DiagnosticStatus(name="noise")))
        return node

    spinning_at_shutdown: list[bool] = []
    with ros_graph(chatter_factory):
        client = PredictorClient(namespace="/busy")
        shutdown = client._executor.shutdown

        def spy(timeout_sec: float | None = None) -> bool:
            spinning_at_shutdown.append(any(t.name == "predictor-client" and t.is_alive()
                                            for t in threading.enumerate()))
            return shutdown(timeout_sec)

        monkeypatch.setattr(client._executor, "shutdown", spy)
        time.sleep(0.3)
        client.close()
    assert spinning_at_shutdown == [False]
    assert broken == []
