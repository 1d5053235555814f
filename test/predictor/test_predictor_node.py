"""The predictor node on a real ROS 2 graph (in-process rclpy, localhost, random domain)."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
from predictor_doubles import EncodingPredictor
from predictor_graph import (
    PERIOD_S,
    Probe,
    connect,
    pose_array,
    rgb_message,
    ros_graph,
    trajectory,
    wait_for,
)
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image
from std_msgs.msg import String

from dreamx_phi_ros.predictor import output
from dreamx_phi_ros.predictor.node import PredictorNode, instruction_qos, qos_profile

PERIOD_NS = round(PERIOD_S * 1e9)


def start(predictor: EncodingPredictor, **parameters: Any) -> Any:
    overrides = [Parameter("image_qos", value="reliable"), Parameter("diagnostics_period",
                                                                     value=0.2)]
    overrides += [Parameter(k, value=v) for k, v in parameters.items()]

    def factory(context: Context) -> PredictorNode:
        return PredictorNode(predictor=predictor, context=context, parameter_overrides=overrides)

    return ros_graph(factory, Probe)


def send_image(probe: Probe, node: PredictorNode, stamp_ns: int, value: int) -> None:
    before = node.counters.get("images_received")
    probe.camera.publish(rgb_message(stamp_ns, value))
    wait_for(lambda: node.counters.get("images_received") > before, what="the image")


def test_one_plan_gives_exactly_t_frames_with_stamps_order_and_completion() -> None:
    predictor = EncodingPredictor(max_frames=9)
    with start(predictor) as (node, probe):
        connect(probe)
        probe.instruction.publish(String(data="put the cube in the box"))
        send_image(probe, node, 5_000_000_000, value=77)
        stamp = 5_000_000_000
        xs = [0.01 * k for k in range(7)]
        probe.send_plan(stamp, xs)
        wait_for(lambda: len(probe.completed()) == 1, what="the completion")
        wait_for(lambda: len(probe.frames) == 7 and len(probe.strips) == 1, what="the frames")
        with probe.lock:
            frames, strip = list(probe.frames), probe.strips[0]
        assert [output.stamp_ns_of(f) for f in frames] == [stamp + k * PERIOD_NS for k in range(7)]
        for k, msg in enumerate(frames):
            assert msg.header.frame_id == "top_optical"
            assert (msg.height, msg.width, msg.encoding) == (12, 16, "rgb8")
            pixels = np.frombuffer(bytes(msg.data), np.uint8).reshape(12, 16, 3)
            assert tuple(pixels[0, 0]) == (k, round(xs[k] * 100), 77)
        assert output.stamp_ns_of(strip) == stamp
        strip_frames = output.filmstrip_frames(strip, 7)
        assert strip_frames[:, 0, 0, 0].tolist() == list(range(7))
        done = probe.completed()[0]
        assert done["plan_stamp_ns"] == str(stamp)
        assert done["frames"] == "7"
        assert done["period_ns"] == str(PERIOD_NS)
        assert done["last_stamp_ns"] == str(stamp + 6 * PERIOD_NS)
        assert done["frame_id"] == "top_optical"
        assert predictor.instructions[-1] == "put the cube in the box"
        # Nothing more arrives: exactly T frames for one plan.
        wait_for(lambda: len(probe.diagnostics) >= 2, what="diagnostics")
        assert len(probe.frames) == 7
        values = {kv.key: kv.value for kv in probe.diagnostics[-1].status[0].values}
        assert values["rollouts_served"] == "1"
        assert values["model"] == "encoding-double"


def test_a_plan_longer_than_the_window_is_chained_up_to_max_horizon() -> None:
    predictor = EncodingPredictor(max_frames=5)
    with start(predictor, max_horizon=9, warmup=False) as (node, probe):
        connect(probe)
        probe.instruction.publish(String(data="hand over"))
        send_image(probe, node, 1_000_000_000, value=77)
        stamp = 1_000_000_000
        xs = [0.01 * k for k in range(9)]
        probe.send_plan(stamp, xs)
        wait_for(lambda: len(probe.completed()) == 1 and len(probe.strips) == 1,
                 what="the completion and filmstrip")
        done = probe.completed()[0]
        assert (done["frames"], done["windows"]) == ("9", "2")
        assert done["last_stamp_ns"] == str(stamp + 8 * PERIOD_NS)
        strip = output.filmstrip_frames(probe.strips[0], 9)[:, 0, 0]
        # Window 0 (poses 0-4) sees the camera (blue 77); window 1 (poses 4-8) starts from
        # window 0's last frame (red 4), and each frame keeps its own pose's x (green).
        assert strip[:, 0].tolist() == [0, 1, 2, 3, 4, 1, 2, 3, 4]
        assert strip[:, 1].tolist() == [round(x * 100) for x in xs]
        assert strip[:, 2].tolist() == [77] * 5 + [4] * 4
        assert predictor.calls == [("predict_many", 1), ("predict", 1)]
        # Past max_horizon the plan is refused, and the reason says how to serve it.
        probe.send_plan(2_000_000_000, [0.0] * 10)
        wait_for(lambda: node.counters.get("dropped_invalid_too_long") == 1, what="the refusal")
        values = {kv.key: kv.value for kv in node_status(probe)}
        assert values["max_horizon"] == "9"


def node_status(probe: Probe) -> list[Any]:
    wait_for(lambda: len(probe.diagnostics) >= 1, what="diagnostics")
    with probe.lock:
        return list(probe.diagnostics[-1].status[0].values)


def test_bad_input_is_counted_and_the_node_keeps_serving() -> None:
    predictor = EncodingPredictor(max_frames=5)
    with start(predictor, plan_timeout=1.5, warn_period=60.0) as (node, probe):
        connect(probe)
        # A plan before any image is dropped and counted.
        probe.send_plan(1_000, [0.0, 0.01, 0.02])
        wait_for(lambda: node.counters.get("dropped_no_image") == 1, what="no_image drop")
        send_image(probe, node, 2_000, value=9)
        # Wrong encoding: counted, the last good image stays.
        before = node.counters.get("images_received")
        depth = rgb_message(3_000, 1, height=4, width=4)
        depth.encoding, depth.step, depth.data = "32FC1", 16, bytes(64)
        probe.camera.publish(depth)
        wait_for(lambda: node.counters.get("images_received") > before, what="bad image")
        assert node.counters.get("image_bad_encoding") == 1
        # Size change: counted, the new frame is used.
        probe.camera.publish(rgb_message(3_500, 10, height=48, width=64))
        wait_for(lambda: node.counters.get("image_size_changed") == 1, what="size change")
        probe.instruction.publish(String(data="  "))
        wait_for(lambda: node.counters.get("instruction_empty") == 1, what="empty instruction")
        # NaN pose, non-unit quaternion, mixed frames, different lengths, too long a horizon.
        nan = pose_array(10_000, [0.0, float("nan"), 0.0])
        probe.left.publish(nan)
        probe.right.publish(pose_array(10_000, [0.0] * 3))
        probe.gripper.publish(trajectory(10_000, 3))
        skewed = pose_array(11_000, [0.0, 0.0, 0.0])
        skewed.poses[1].orientation.w = 0.5
        probe.left.publish(skewed)
        probe.left.publish(pose_array(12_000, [0.0] * 3))
        probe.right.publish(pose_array(12_000, [0.0] * 3, frame_id="table"))
        probe.gripper.publish(trajectory(12_000, 3))
        probe.left.publish(pose_array(13_000, [0.0] * 3))
        probe.right.publish(pose_array(13_000, [0.0] * 4))
        probe.gripper.publish(trajectory(13_000, 3))
        probe.send_plan(14_000, [0.0] * 6)
        # A partial plan (no gripper) times out.
        probe.left.publish(pose_array(15_000, [0.0] * 3))
        probe.right.publish(pose_array(15_000, [0.0] * 3))
        expected = {
            "dropped_invalid_bad_pose": 2,
            "dropped_invalid_mixed_frames": 1, "dropped_invalid_length_mismatch": 1,
            "dropped_invalid_too_long": 1, "dropped_partial": 1,
        }
        wait_for(lambda: all(node.counters.get(k) >= v for k, v in expected.items()),
                 what=lambda: f"counters {expected}, have {node.counters.snapshot()}")
        # Still serving: a good plan gets its frames, made from the resized new image.
        probe.send_plan(20_000, [0.0, 0.01, 0.02, 0.03])
        wait_for(lambda: len(probe.completed()) == 1, what="the good plan")
        assert probe.completed()[0]["plan_stamp_ns"] == "20000"
        wait_for(lambda: len(probe.frames) == 4, what="the four frames")
        with probe.lock:
            assert [f.data[2] for f in probe.frames] == [10] * 4
        snapshot = node.counters.snapshot()
        assert {k: snapshot[k] for k in expected} == expected
        assert node.counters.get("rollouts_served") == 1
        assert len(probe.dropped()) == 7  # no_image + five invalid + one partial
        values = node.diagnostics_values()
        assert values["plans_dropped_invalid"] == 5
        assert values["plans_dropped_partial"] == 1


def test_a_burst_of_plans_is_batched_into_one_predict_many_call() -> None:
    gate = threading.Event()
    predictor = EncodingPredictor(max_frames=5, gate=gate)
    with start(predictor, max_batch=8, max_plan_age=60.0, warmup=False) as (node, probe):
        connect(probe)
        send_image(probe, node, 1_000_000, value=3)
        probe.send_plan(1_000_000, [0.0] * 5)  # holds the model until the gate opens
        wait_for(lambda: len(predictor.calls) == 1, what="the first call")
        for i in range(1, 6):
            probe.send_plan(1_000_000 + i, [0.01 * i] * 5)
        wait_for(lambda: node.counters.get("plans_received") == 6, what="the burst")
        gate.set()
        wait_for(lambda: len(probe.completed()) == 6, timeout_s=15.0, what="six rollouts")
        assert predictor.calls == [("predict", 1), ("predict_many", 5)]
        batched = {int(d["plan_stamp_ns"]): d for d in probe.completed()[1:]}
        assert sorted(batched) == [1_000_000 + i for i in range(1, 6)]
        assert {d["batch_size"] for d in batched.values()} == {"5"}
        with probe.lock:
            strips = {output.stamp_ns_of(s): output.filmstrip_frames(s, 5) for s in probe.strips}
        for i in range(1, 6):  # each filmstrip is its own plan's rollout
            assert strips[1_000_000 + i][0, 0, 0, 1] == i


def test_stale_plans_are_dropped_when_their_turn_comes() -> None:
    gate = threading.Event()
    predictor = EncodingPredictor(max_frames=5, gate=gate)
    with start(predictor, max_plan_age=0.2, warmup=False) as (node, probe):
        connect(probe)
        send_image(probe, node, 1_000, value=3)
        probe.send_plan(1_000, [0.0] * 3)
        wait_for(lambda: len(predictor.calls) == 1, what="the first call")
        probe.send_plan(2_000, [0.0] * 3)
        wait_for(lambda: node.counters.get("plans_received") == 2, what="the second plan")
        time.sleep(0.4)  # the second plan waits longer than max_plan_age for the busy model
        gate.set()
        wait_for(lambda: node.counters.get("dropped_stale") == 1, what="the stale drop")
        wait_for(lambda: probe.dropped() == ["dropped: stale"], what="the stale notice")
        assert node.counters.get("rollouts_served") == 1


@pytest.mark.parametrize("arms", [["left"]])
def test_single_arm_robot_gets_identity_for_the_other_arm(arms: list[str]) -> None:
    seen: list[Any] = []

    class Recording(EncodingPredictor):
        def predict(self, frame: Any, instruction: str, poses: Any, grippers: Any, *,
                    seed: int = 0, steps: int | None = None) -> Any:
            seen.append((poses.copy(), grippers.copy()))
            return super().predict(frame, instruction, poses, grippers, seed=seed, steps=steps)

    predictor = Recording(max_frames=5)
    with start(predictor, arms=arms, warmup=False) as (node, probe):
        wait_for(lambda: probe.left.get_subscription_count() > 0
                 and probe.camera.get_subscription_count() > 0, what="discovery")
        assert probe.right.get_subscription_count() == 0
        send_image(probe, node, 1_000, value=3)
        probe.left.publish(pose_array(1_000, [0.1, 0.2, 0.3]))
        probe.gripper.publish(trajectory(1_000, 3, names=("left",), value=0.25))
        wait_for(lambda: len(probe.completed()) == 1, what="the rollout")
    poses, grippers = seen[0]
    assert poses.shape == (2, 3, 4, 4)
    assert np.allclose(poses[0, :, 0, 3], [0.1, 0.2, 0.3])
    assert np.allclose(poses[1], np.eye(4))
    assert np.allclose(grippers, [[0.25] * 3, [0.0] * 3])


@pytest.mark.parametrize("durability", ["volatile", "transient_local"])
def test_goal_topic_adds_the_final_frame_distance_to_the_completion(durability: str) -> None:
    """An ordinary (volatile) goal publisher matches the node as well as a latched one."""
    predictor = EncodingPredictor(max_frames=5)
    goal_qos = qos_profile("reliable", 1) if durability == "volatile" else instruction_qos()
    with start(predictor, goal_topic="goal/image", warmup=False) as (node, probe):
        goal = probe.create_publisher(Image, "goal/image", goal_qos)
        connect(probe)
        wait_for(lambda: goal.get_subscription_count() > 0, what="goal discovery")
        goal.publish(rgb_message(0, 0, height=12, width=16))
        send_image(probe, node, 1_000, value=0)
        wait_for(lambda: node._goal is not None, what="the goal")
        probe.send_plan(1_000, [0.0] * 3)
        wait_for(lambda: len(probe.completed()) == 1, what="the rollout")
    # Final frame k = 2: red channel 2, others 0 -> RMS over three channels = (2/255)/sqrt(3).
    distance = float(probe.completed()[0]["goal_distance"])
    assert distance == pytest.approx(2 / 255 / np.sqrt(3), abs=1e-6)


def test_with_sim_time_and_no_clock_partial_plans_time_out_and_diagnostics_are_published() -> None:
    """plan_timeout and diagnostics_period are wall time: a simulator that is paused, or has not
    published /clock yet, stops neither."""
    predictor = EncodingPredictor(max_frames=5)
    with start(predictor, warmup=False, plan_timeout=0.2, use_sim_time=True) as (node, probe):
        connect(probe)
        probe.left.publish(pose_array(1_000, [0.0] * 3))
        wait_for(lambda: probe.dropped() == ["dropped: partial"], what="the partial plan's drop")
        wait_for(lambda: len(probe.diagnostics) >= 1, what="diagnostics")
        assert node.get_clock().now().nanoseconds == 0  # no /clock: ROS time stands still


def test_a_model_error_drops_the_plan_and_the_node_keeps_serving() -> None:
    class Flaky(EncodingPredictor):
        failures = 1

        def predict(self, *args: Any, **kwargs: Any) -> Any:
            if self.failures:
                self.failures -= 1
                raise RuntimeError("CUDA error: illegal memory access")
            return super().predict(*args, **kwargs)

    predictor = Flaky(max_frames=5)
    with start(predictor, warmup=False) as (node, probe):
        connect(probe)
        send_image(probe, node, 1_000, value=1)
        probe.send_plan(1_000, [0.0] * 3)
        wait_for(lambda: probe.dropped() == ["dropped: model_error"], what="the model error")
        probe.send_plan(2_000, [0.0] * 3)
        wait_for(lambda: len(probe.completed()) == 1, what="the next rollout")
        assert node.counters.get("dropped_model_error") == 1


def test_plan_period_zero_takes_the_model_frame_period() -> None:
    """A model trained on frames 0.2 s apart is served 0.2 s plans without a plan_period; a
    plan at the old default spacing is then refused, not predicted at the wrong times."""
    from types import SimpleNamespace

    from model.config import TrainedOnConfig

    predictor = EncodingPredictor(max_frames=5)
    predictor.config = SimpleNamespace(trained_on=TrainedOnConfig(frame_period_s=0.2))  # type: ignore[attr-defined]
    with start(predictor, warn_period=60.0) as (node, probe):
        assert node.config.plan_period == 0.0
        assert node.plan_period == pytest.approx(0.2)
        connect(probe)
        send_image(probe, node, 1_000, value=3)
        probe.left.publish(pose_array(5_000, [0.0] * 3))
        probe.right.publish(pose_array(5_000, [0.0] * 3))
        probe.gripper.publish(trajectory(5_000, 3))  # 0.1 s apart
        wait_for(lambda: node.counters.get("dropped_invalid_bad_period") == 1,
                 what=lambda: f"a bad_period drop, have {node.counters.snapshot()}")
        probe.left.publish(pose_array(6_000, [0.0] * 3))
        probe.right.publish(pose_array(6_000, [0.0] * 3))
        probe.gripper.publish(trajectory(6_000, 3, period_s=0.2))
        wait_for(lambda: len(probe.completed()) == 1, what="the 0.2 s plan")
        done = probe.completed()[0]
        assert done["period_ns"] == str(200_000_000)
        assert done["last_stamp_ns"] == str(6_000 + 2 * 200_000_000)


def test_switch_interval_parameter_sets_the_interpreters_and_zero_leaves_it() -> None:
    import sys

    before = sys.getswitchinterval()
    try:
        sys.setswitchinterval(0.005)
        with start(EncodingPredictor(max_frames=5), warmup=False, switch_interval_ms=0.0):
            assert sys.getswitchinterval() == pytest.approx(0.005)
        with start(EncodingPredictor(max_frames=5), warmup=False, switch_interval_ms=0.5):
            assert sys.getswitchinterval() == pytest.approx(0.0005)
    finally:
        sys.setswitchinterval(before)


def test_close_waits_for_the_rollout_in_progress_then_serves_no_more() -> None:
    gate = threading.Event()
    predictor = EncodingPredictor(max_frames=5, gate=gate)
    with start(predictor, warmup=False) as (node, probe):
        connect(probe)
        send_image(probe, node, 1_000, value=3)
        probe.send_plan(1_000, [0.0] * 3)
        wait_for(lambda: len(predictor.calls) == 1, what="the first call")
        assert node.close(timeout_s=0.2) is False  # the model is still held by the gate
        gate.set()
        assert node.close(timeout_s=10.0) is True
        wait_for(lambda: len(probe.completed()) == 1, what="the rollout that was running")
        probe.send_plan(2_000, [0.0] * 3)
        wait_for(lambda: node.counters.get("plans_received") == 2, what="the second plan")
        time.sleep(0.2)
        assert predictor.calls == [("predict", 1)]  # closed: the second plan is not served


def test_an_error_in_the_serving_code_is_counted_and_the_node_keeps_serving(
        monkeypatch: pytest.MonkeyPatch) -> None:
    predictor = EncodingPredictor(max_frames=5)
    with start(predictor, warmup=False) as (node, probe):
        run = node._run
        failures = [ValueError("a bug in the node")]

        def flaky_run(*args: Any) -> None:
            if failures:
                raise failures.pop()
            run(*args)

        monkeypatch.setattr(node, "_run", flaky_run)
        connect(probe)
        send_image(probe, node, 1_000, value=3)
        probe.send_plan(1_000, [0.0] * 3)
        wait_for(lambda: node.counters.get("serve_errors") == 1, what="the counted error")
        probe.send_plan(2_000, [0.0] * 3)
        wait_for(lambda: len(probe.completed()) == 1, what="the next rollout")


def test_a_failure_serving_one_plan_of_a_batch_drops_it_and_serves_the_rest(
        monkeypatch: pytest.MonkeyPatch) -> None:
    gate = threading.Event()
    predictor = EncodingPredictor(max_frames=5, gate=gate)
    with start(predictor, max_plan_age=60.0, warmup=False, warn_period=60.0) as (node, probe):
        fill = node._strip_msg.fill_filmstrip

        def failing(frames: Any, plan_stamp_ns: int, frame_id: str) -> Any:
            if plan_stamp_ns == 2_000:
                raise ValueError("a bug in the filmstrip")
            return fill(frames, plan_stamp_ns, frame_id)

        monkeypatch.setattr(node._strip_msg, "fill_filmstrip", failing)
        connect(probe)
        send_image(probe, node, 1_000, value=3)
        probe.send_plan(1_000, [0.0] * 3)  # holds the model until the gate opens
        wait_for(lambda: len(predictor.calls) == 1, what="the first call")
        probe.send_plan(2_000, [0.0] * 3)
        probe.send_plan(3_000, [0.0] * 3)
        wait_for(lambda: node.counters.get("plans_received") == 3, what="the batch")
        gate.set()
        wait_for(lambda: len(probe.completed()) == 2 and len(probe.dropped()) == 1,
                 what=lambda: f"two rollouts and a drop, have {node.counters.snapshot()}")
        assert predictor.calls == [("predict", 1), ("predict_many", 2)]
        assert [d["plan_stamp_ns"] for d in probe.completed()] == ["1000", "3000"]
        with probe.lock:
            notice = output.status_values(next(s for s in probe.rollouts
                                               if s.message.startswith("dropped")))
        assert (notice["plan_stamp_ns"], notice["reason"]) == ("2000", "serve_error")
        assert "a bug in the filmstrip" in notice["detail"]
        assert node.counters.get("serve_errors") == 1
        assert node.counters.get("dropped_serve_error") == 1


def test_repeated_parts_refuse_a_plan_and_late_parts_of_a_served_one_are_only_counted() -> None:
    predictor = EncodingPredictor(max_frames=5)
    with start(predictor, warmup=False, plan_timeout=5.0, warn_period=60.0) as (node, probe):
        connect(probe)
        send_image(probe, node, 1_000, value=3)
        probe.send_plan(1_000, [0.0] * 3)
        wait_for(lambda: len(probe.completed()) == 1, what="the rollout")
        probe.left.publish(pose_array(1_000, [0.0] * 3))  # late: the plan was served
        wait_for(lambda: node.counters.get("ignored_served_plan") == 1, what="the late part")
        # One stamp, two left arms: refused by name, not served from pieces of both plans.
        probe.left.publish(pose_array(2_000, [0.1] * 3))
        probe.left.publish(pose_array(2_000, [0.2] * 3))
        wait_for(lambda: probe.dropped() == ["dropped: invalid_duplicate_part"],
                 what=lambda: f"the duplicate's drop, have {node.counters.snapshot()}")
        probe.right.publish(pose_array(2_000, [0.0] * 3))
        probe.gripper.publish(trajectory(2_000, 3))
        wait_for(lambda: node.counters.get("ignored_rejected_plan") == 2, what="its other parts")
        assert node._assembler.pending == 0
        assert len(probe.completed()) == 1
        assert probe.dropped() == ["dropped: invalid_duplicate_part"]  # no `partial` later


def test_malformed_parts_of_a_refused_or_served_plan_are_ignored_not_refused_again() -> None:
    predictor = EncodingPredictor(max_frames=5)
    with start(predictor, warmup=False, plan_timeout=5.0, warn_period=60.0) as (node, probe):
        connect(probe)
        send_image(probe, node, 1_000, value=3)
        # NaN in both arms (an IK failure): one plan, one refusal.
        probe.left.publish(pose_array(2_000, [0.0, float("nan"), 0.0]))
        probe.right.publish(pose_array(2_000, [0.0, float("nan"), 0.0]))
        probe.gripper.publish(trajectory(2_000, 3))
        wait_for(lambda: node.counters.get("ignored_rejected_plan") == 2, what="its other parts")
        # A served plan, then a malformed repeat of one of its parts.
        probe.send_plan(3_000, [0.0] * 3)
        wait_for(lambda: len(probe.completed()) == 1, what="the rollout")
        probe.left.publish(pose_array(3_000, [float("nan")] * 3))
        wait_for(lambda: node.counters.get("ignored_served_plan") == 1, what="the late part")
        assert probe.dropped() == ["dropped: invalid_bad_pose"]
        assert node.counters.get("dropped_invalid_bad_pose") == 1


def test_each_plan_is_predicted_from_the_image_at_or_before_its_stamp() -> None:
    gate = threading.Event()
    predictor = EncodingPredictor(max_frames=5, gate=gate)
    with start(predictor, max_batch=8, max_plan_age=60.0, warmup=False,
               observation_memory=3) as (node, probe):
        connect(probe)
        for second in (1, 2, 3, 4):  # the image of second 1 leaves the memory of 3
            send_image(probe, node, second * 1_000_000_000, value=10 * second)
        probe.send_plan(9_000_000_000, [0.0] * 5)  # newer than every image: the newest; holds
        wait_for(lambda: len(predictor.calls) == 1, what="the first call")
        plans = {2_000_000_000: 20, 2_000_000_001: 20, 3_500_000_000: 30,  # at or before
                 500_000_000: 40}  # older than every kept image: the newest, and counted
        for stamp in plans:
            probe.send_plan(stamp, [0.0] * 5)
        wait_for(lambda: node.counters.get("plans_received") == 5, what="the plans")
        gate.set()
        wait_for(lambda: len(probe.completed()) == 5, timeout_s=15.0, what="five rollouts")
        done = {int(d["plan_stamp_ns"]): d for d in probe.completed()}
        assert done[9_000_000_000]["observation_stamp_ns"] == str(4_000_000_000)
        with probe.lock:
            strips = {output.stamp_ns_of(s): output.filmstrip_frames(s, 5) for s in probe.strips}
        assert strips[9_000_000_000][0, 0, 0, 2] == 40
        for stamp, value in plans.items():
            assert strips[stamp][0, 0, 0, 2] == value, stamp
            assert done[stamp]["observation_stamp_ns"] == str(value // 10 * 1_000_000_000)
        # one call per observation, in queue order: 2 s (two plans), 3 s, then 4 s
        assert predictor.calls == [("predict", 1), ("predict_many", 2), ("predict", 1),
                                   ("predict", 1)]
        assert node.counters.get("observation_not_kept") == 1


def test_a_goal_latched_before_the_node_started_reaches_it() -> None:
    from rclpy.node import Node

    predictor = EncodingPredictor(max_frames=5)

    def planner(context: Context) -> Node:  # made first: its goal is out before the node subscribes
        node = Node("latching_planner", context=context)
        node.goal = node.create_publisher(Image, "goal/image", instruction_qos())  # type: ignore[attr-defined]
        node.goal.publish(rgb_message(0, 0, height=12, width=16))  # type: ignore[attr-defined]
        return node

    overrides = [Parameter("image_qos", value="reliable"), Parameter("goal_topic", value="goal/image"),
                 Parameter("warmup", value=False)]

    def factory(context: Context) -> PredictorNode:
        return PredictorNode(predictor=predictor, context=context, parameter_overrides=overrides)

    with ros_graph(planner, factory, Probe) as (_, node, probe):
        wait_for(lambda: node._goal is not None, what="the latched goal")
        connect(probe)
        send_image(probe, node, 1_000, value=0)
        probe.send_plan(1_000, [0.0] * 3)
        wait_for(lambda: len(probe.completed()) == 1, what="the rollout")
    assert float(probe.completed()[0]["goal_distance"]) == pytest.approx(2 / 255 / np.sqrt(3), abs=1e-6)


def test_a_batch_keeps_one_observation_while_images_arrive() -> None:
    from dreamx_phi_ros.predictor.core import ObservationMemory, Plan
    from dreamx_phi_ros.predictor.node import Observation

    class Arriving(ObservationMemory[Observation]):
        """An image arrives right after each lookup, as the camera's callback may, on the
        executor thread, while the model thread looks up a batch."""

        def at(self, stamp_ns: int) -> tuple[Observation, bool] | None:
            found = super().at(stamp_ns)
            self.add(len(self) + 1, Observation(np.zeros((12, 16, 3), np.uint8), len(self) + 1, "c"))
            return found

        def at_each(self, stamps_ns: list[int]) -> list[tuple[Observation, bool] | None]:
            found = super().at_each(stamps_ns)
            self.add(len(self) + 1, Observation(np.zeros((12, 16, 3), np.uint8), len(self) + 1, "c"))
            return found

    with start(EncodingPredictor(max_frames=5), warmup=False) as (node, _):
        node._observations = Arriving(30)
        node._observations.add(1, Observation(np.zeros((12, 16, 3), np.uint8), 1, "c"))
        plans = [Plan(stamp_ns=10**9 + k, period_ns=1, poses=np.zeros((2, 3, 4, 4)),
                      grippers=np.zeros((2, 3)), received_s=0.0) for k in range(3)]
        taken = node._observed(plans)  # all newer than every image: the newest, one for all
        assert taken is not None
        assert (len(taken[0]), taken[1].stamp_ns) == (3, 1)


def test_plans_of_another_observation_wait_for_the_next_model_call() -> None:
    # One model call per take: the plans of a later image go back to the queue, where their age
    # and a close are checked again, rather than running one call after another unchecked.
    from dreamx_phi_ros.predictor.core import Plan
    from dreamx_phi_ros.predictor.node import Observation

    with start(EncodingPredictor(max_frames=5), warmup=False) as (node, _):
        for stamp in (5, 10):
            node._observations.add(stamp, Observation(np.zeros((12, 16, 3), np.uint8), stamp, "c"))
        plans = [Plan(stamp_ns=stamp, period_ns=1, poses=np.zeros((2, 3, 4, 4)),
                      grippers=np.zeros((2, 3)), received_s=0.0) for stamp in (6, 11, 7)]
        taken = node._observed(plans)
        assert taken is not None
        assert ([p.stamp_ns for p in taken[0]], taken[1].stamp_ns) == ([6, 7], 5)
        assert len(node._queue) == 1
        later, stale = node._queue.take(0.0, 1.0, 8)
        assert ([p.stamp_ns for p in later], stale) == ([11], [])


def test_a_volatile_goal_publisher_is_no_incompatible_qos_warning(
        capfd: pytest.CaptureFixture[str]) -> None:
    from rclpy.node import Node

    from dreamx_phi_ros.predictor.node import goal_qos

    def planner(context: Context) -> Node:
        node = Node("volatile_planner", context=context)
        node.goal = node.create_publisher(Image, "goal/image", goal_qos())  # type: ignore[attr-defined]
        return node

    overrides = [Parameter("goal_topic", value="goal/image"), Parameter("warmup", value=False)]

    def factory(context: Context) -> PredictorNode:
        return PredictorNode(predictor=EncodingPredictor(max_frames=5), context=context,
                             parameter_overrides=overrides)

    with ros_graph(factory, planner) as (node, publisher):
        wait_for(lambda: node.counters.get("goal_volatile_publishers") == 1,
                 what="the transient-local subscription's incompatible-QoS event")
        publisher.goal.publish(rgb_message(0, 0, height=12, width=16))
        wait_for(lambda: node._goal is not None, what="the goal, on the volatile subscription")
    logged = capfd.readouterr().err
    assert "[predictor]: New publisher discovered on topic 'goal/image'" not in logged


def test_a_plan_older_than_the_memory_names_both_causes(monkeypatch: pytest.MonkeyPatch) -> None:
    from dreamx_phi_ros.predictor.core import Plan
    from dreamx_phi_ros.predictor.node import Observation

    with start(EncodingPredictor(max_frames=5), warmup=False, observation_memory=2) as (node, _):
        warned: list[str] = []
        monkeypatch.setattr(node, "_bad_input", lambda counter, message: warned.append(message))
        for stamp in (5, 6):
            node._observations.add(stamp, Observation(np.zeros((12, 16, 3), np.uint8), stamp, "c"))
        plan = Plan(stamp_ns=1, period_ns=1, poses=np.zeros((2, 3, 4, 4)),
                    grippers=np.zeros((2, 3)), received_s=0.0)
        taken = node._observed([plan])
        assert taken is not None
        plans, observation = taken
        assert (plans, observation.stamp_ns) == ([plan], 6)
        # a plan that waited in the queue while its image left the memory, not only a clock
        assert "another clock than the camera, or did it wait longer" in warned[0]
        assert "raise observation_memory" in warned[0]
