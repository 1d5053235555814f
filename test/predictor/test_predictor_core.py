"""The predictor's pure core: conversion rules, plan assembly and validation, the batching queue."""

from __future__ import annotations

import numpy as np
import pytest
from predictor_graph import pose_array, rgb_message, trajectory

from dreamx_phi_ros.predictor.convert import (
    InputError,
    compressed_to_rgb,
    fit_frame,
    image_to_rgb,
    posearray_to_poses,
    trajectory_to_arrays,
)
from dreamx_phi_ros.predictor.core import (
    ArmPart,
    AssemblyConfig,
    GripperPart,
    IgnoredPartError,
    LatencyWindow,
    ObservationMemory,
    Plan,
    PlanAssembler,
    PlanQueue,
    RateLimiter,
)


def arm(xs: list[float], frame_id: str = "world") -> ArmPart:
    return ArmPart(frame_id=frame_id, poses=posearray_to_poses(pose_array(0, xs), where="t"))


def gripper(horizon: int, names: tuple[str, ...] = ("left", "right"), value: float = 0.5,
            period: float = 0.1) -> GripperPart:
    names_, positions, times = trajectory_to_arrays(trajectory(0, horizon, period, names, value))
    return GripperPart(names=tuple(names_), positions=positions, times_s=times)


def test_parts_are_matched_by_stamp_in_any_order() -> None:
    assembler = PlanAssembler(AssemblyConfig(max_frames=5))
    assert assembler.add_gripper(7, gripper(3), now_s=0.0) is None
    assert assembler.add_arm("right", 8, arm([0.0] * 3), now_s=0.0) is None
    assert assembler.add_arm("left", 7, arm([0.1, 0.2, 0.3]), now_s=0.1) is None
    plan = assembler.add_arm("right", 7, arm([0.4] * 3), now_s=0.2)
    assert plan is not None
    assert plan.stamp_ns == 7
    assert plan.received_s == 0.2
    assert plan.poses.shape == (2, 3, 4, 4)
    assert plan.poses[0, :, 0, 3].tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert plan.poses[1, :, 0, 3].tolist() == pytest.approx([0.4] * 3)
    assert plan.frame_stamps_ns() == [7, 7 + 100_000_000, 7 + 200_000_000]
    assert assembler.pending == 1  # stamp 8 still waits


def test_partial_plans_time_out_and_the_pending_set_is_bounded() -> None:
    assembler = PlanAssembler(AssemblyConfig(timeout_s=0.5, max_pending=2))
    assembler.add_arm("left", 1, arm([0.0] * 3), now_s=0.0)
    assembler.add_arm("left", 2, arm([0.0] * 3), now_s=0.4)
    assert assembler.expire(now_s=0.6) == [1]
    for stamp in (3, 4):
        assembler.add_arm("left", stamp, arm([0.0] * 3), now_s=0.7)
    assert assembler.expire(now_s=0.7) == [2]
    assert assembler.pending == 2


def test_late_parts_of_a_timed_out_plan_are_ignored_not_a_second_partial_plan() -> None:
    assembler = PlanAssembler(AssemblyConfig(timeout_s=0.5))
    assembler.add_arm("left", 7, arm([0.0] * 3), now_s=0.0)
    assert assembler.expire(now_s=0.6) == [7]
    with pytest.raises(IgnoredPartError, match="plan 7 was refused") as caught:
        assembler.add_arm("right", 7, arm([0.0] * 3), now_s=0.7)
    assert caught.value.reason == "rejected_plan"
    assert assembler.pending == 0
    assert assembler.expire(now_s=1.0) == []  # one plan, one `partial`
    assert assembler.add_arm("left", 7, arm([0.0] * 3), now_s=1.2) is None  # then free again


def test_a_refused_stamp_is_ignored_for_plan_timeout_then_a_retry_is_assembled() -> None:
    assembler = PlanAssembler(AssemblyConfig(timeout_s=0.5))
    assembler.add_arm("left", 5, arm([0.0] * 3), now_s=0.0)
    assembler.add_arm("right", 5, arm([0.0] * 3), now_s=0.0)
    with pytest.raises(InputError) as caught:
        assembler.add_gripper(5, gripper(3, period=0.2), now_s=0.0)
    assert caught.value.reason == "bad_period"
    assembler.reject(5, now_s=0.1)
    # The refused plan's own parts, still arriving: ignored with a reason, no new partial plan.
    with pytest.raises(IgnoredPartError, match=r"plan/left 5 ignored: plan 5 was refused") as ignored:
        assembler.add_arm("left", 5, arm([0.0] * 3), now_s=0.5)
    assert ignored.value.reason == "rejected_plan"
    assert assembler.pending == 0
    assert assembler.expire(now_s=0.55) == []
    # After plan_timeout the stamp is free again: the corrected plan is served.
    assert assembler.add_arm("left", 5, arm([0.1] * 3), now_s=0.7) is None
    assert assembler.add_arm("right", 5, arm([0.0] * 3), now_s=0.7) is None
    plan = assembler.add_gripper(5, gripper(3), now_s=0.7)
    assert plan is not None
    assert plan.poses[0, :, 0, 3].tolist() == pytest.approx([0.1] * 3)


@pytest.mark.parametrize("topic", ["left", "gripper"])
def test_a_second_part_for_one_topic_refuses_the_plan(topic: str) -> None:
    """Two parts for one arm (or two gripper trajectories) with one stamp are two plans: the
    stamp is refused, never served from pieces of both."""
    assembler = PlanAssembler(AssemblyConfig())

    def add(x: float) -> object:
        if topic == "gripper":
            return assembler.add_gripper(9, gripper(3, value=x), now_s=0.0)
        return assembler.add_arm("left", 9, arm([x] * 3), now_s=0.0)

    add(0.1)
    with pytest.raises(InputError, match=f"plan 9: a second plan/{topic} part arrived") as caught:
        add(0.2)
    assert caught.value.reason == "duplicate_part"


def test_late_parts_of_a_served_plan_are_ignored_not_a_new_partial_plan() -> None:
    assembler = PlanAssembler(AssemblyConfig(timeout_s=0.5))
    assembler.add_arm("left", 3, arm([0.0] * 3), now_s=0.0)
    assembler.add_arm("right", 3, arm([0.0] * 3), now_s=0.0)
    assert assembler.add_gripper(3, gripper(3), now_s=0.0) is not None
    with pytest.raises(IgnoredPartError, match="plan 3 was complete") as caught:
        assembler.add_arm("left", 3, arm([0.0] * 3), now_s=0.1)
    assert caught.value.reason == "served_plan"
    assert assembler.pending == 0
    assert assembler.expire(now_s=1.0) == []  # nothing to time out as `partial`


def test_latency_window_reads_wait_for_an_add_in_progress() -> None:
    """The model thread adds while the diagnostics timer reads: a read never sees half an add."""
    import threading
    from collections import deque

    inside, release = threading.Event(), threading.Event()

    class SlowDeque(deque[float]):
        def append(self, value: float) -> None:
            super().append(value)
            inside.set()
            release.wait(5.0)  # the add is now past its append, before its trim

    window = LatencyWindow(size=2, values=SlowDeque([1.0, 1.0]))
    adder = threading.Thread(target=window.add, args=(4.0,))
    adder.start()
    assert inside.wait(5.0)
    read: list[float] = []
    reader = threading.Thread(target=lambda: read.append(window.percentile(100)))
    reader.start()
    reader.join(0.2)
    assert read == []  # still waiting for the add
    release.set()
    adder.join(5.0)
    reader.join(5.0)
    assert read == [4.0]
    assert list(window.values) == [1.0, 4.0]


@pytest.mark.parametrize(
    ("left", "right", "grip", "reason"),
    [
        (arm([0.0] * 3), arm([0.0] * 3, "table"), gripper(3), "mixed_frames"),
        (arm([0.0] * 3, "table"), arm([0.0] * 3, "table"), gripper(3), "wrong_frame"),
        (arm([0.0] * 3), arm([0.0] * 4), gripper(3), "length_mismatch"),
        (arm([0.0] * 3), arm([0.0] * 3), gripper(4), "length_mismatch"),
        (arm([0.0] * 6), arm([0.0] * 6), gripper(6), "too_long"),
        (arm([0.0]), arm([0.0]), gripper(1), "too_short"),
        (arm([0.0] * 3), arm([0.0] * 3), gripper(3, names=("left",)), "bad_gripper"),
        (arm([0.0] * 3), arm([0.0] * 3), gripper(3, value=1.5), "bad_gripper"),
        (arm([0.0] * 3), arm([0.0] * 3), gripper(3, period=0.2), "bad_period"),
    ],
)
def test_invalid_plans_are_refused_with_their_reason(
    left: ArmPart, right: ArmPart, grip: GripperPart, reason: str
) -> None:
    assembler = PlanAssembler(AssemblyConfig(max_frames=5))
    assembler.add_arm("left", 1, left, now_s=0.0)
    assembler.add_arm("right", 1, right, now_s=0.0)
    with pytest.raises(InputError) as caught:
        assembler.add_gripper(1, grip, now_s=0.0)
    assert caught.value.reason == reason
    assert "plan 1" in str(caught.value)


def test_pose_conversion_refuses_nan_and_non_unit_quaternions() -> None:
    msg = pose_array(0, [0.0, float("nan")])
    with pytest.raises(InputError, match="plan/left 7: .*NaN") as caught:
        posearray_to_poses(msg, where="plan/left 7")
    assert caught.value.reason == "bad_pose"
    msg = pose_array(0, [0.0, 0.0])
    msg.poses[0].orientation.z = 1.0  # norm sqrt(2)
    with pytest.raises(InputError, match=r"has norm 1.41421") as caught:
        posearray_to_poses(msg, where="plan/left")
    assert caught.value.reason == "bad_pose"
    msg.poses[0].orientation.w = 0.0  # 180 degrees about z: a unit quaternion
    matrix = posearray_to_poses(msg, where="plan/left")[0]
    assert np.allclose(matrix[:3, :3], np.diag([-1.0, -1.0, 1.0]))


def test_image_conversion_handles_encodings_and_refuses_the_rest() -> None:
    bgr = rgb_message(0, 0, height=2, width=3, encoding="bgr8")
    pixels = np.zeros((2, 3, 3), np.uint8)
    pixels[..., 0] = 200  # blue in bgr8
    bgr.data = pixels.tobytes()
    assert image_to_rgb(bgr)[0, 0].tolist() == [0, 0, 200]
    mono = rgb_message(0, 42, height=2, width=3, encoding="mono8")
    assert image_to_rgb(mono).shape == (2, 3, 3)
    with pytest.raises(InputError, match="16UC1") as caught:
        image_to_rgb(rgb_message(0, 0, encoding="16UC1"))
    assert caught.value.reason == "bad_encoding"
    short = rgb_message(0, 0, height=4, width=4)
    short.data = bytes(10)
    with pytest.raises(InputError, match="camera image: ") as caught:
        image_to_rgb(short)
    assert caught.value.reason == "bad_image"
    assert fit_frame(np.zeros((48, 64, 3), np.uint8), (12, 16)).shape == (12, 16, 3)


def test_compressed_images_decode_to_rgb_and_garbage_is_refused() -> None:
    import cv2
    from sensor_msgs.msg import CompressedImage

    bgr = np.zeros((8, 8, 3), np.uint8)
    bgr[..., 2] = 255  # red
    ok, png = cv2.imencode(".png", bgr)
    assert ok
    msg = CompressedImage(format="png", data=png.tobytes())
    assert compressed_to_rgb(msg)[0, 0].tolist() == [255, 0, 0]
    with pytest.raises(InputError, match="could not be decoded"):
        compressed_to_rgb(CompressedImage(format="jpeg", data=b"not an image"))
    ok, depth = cv2.imencode(".png", np.full((4, 4), 1000, np.uint16))
    with pytest.raises(InputError, match="decodes to uint16") as caught:
        compressed_to_rgb(CompressedImage(format="16UC1; png compressed", data=depth.tobytes()))
    assert caught.value.reason == "bad_encoding"


def _plan(stamp: int, received_s: float, horizon: int = 3) -> Plan:
    return Plan(stamp_ns=stamp, period_ns=1, poses=np.zeros((2, horizon, 4, 4)),
                grippers=np.zeros((2, horizon)), received_s=received_s)


def test_queue_drops_stale_plans_and_batches_plans_of_one_horizon() -> None:
    queue = PlanQueue(depth=8)
    queue.push(_plan(1, 0.0))
    queue.push(_plan(2, 0.9))
    queue.push(_plan(3, 1.0, horizon=5))
    queue.push(_plan(4, 1.0))
    queue.push(_plan(5, 1.0))
    batch, stale = queue.take(now_s=1.5, max_age_s=1.0, max_batch=2)
    assert [p.stamp_ns for p in stale] == [1]
    assert [p.stamp_ns for p in batch] == [2, 4]
    batch, stale = queue.take(now_s=1.5, max_age_s=1.0, max_batch=8)
    assert ([p.stamp_ns for p in batch], stale) == ([3], [])
    batch, _ = queue.take(now_s=1.5, max_age_s=1.0, max_batch=8)
    assert [p.stamp_ns for p in batch] == [5]
    assert len(queue) == 0


def test_queue_overflow_drops_the_oldest() -> None:
    queue = PlanQueue(depth=2)
    assert queue.push(_plan(1, 0.0)) is None
    assert queue.push(_plan(2, 0.0)) is None
    dropped = queue.push(_plan(3, 0.0))
    assert dropped is not None
    assert dropped.stamp_ns == 1


def test_queue_takes_back_plans_at_its_front() -> None:
    queue = PlanQueue(depth=3)
    for stamp in (1, 2, 3):
        queue.push(_plan(stamp, 0.0))
    batch, _ = queue.take(now_s=0.0, max_age_s=1.0, max_batch=2)
    queue.push(_plan(4, 0.0))
    queue.push(_plan(5, 0.0))
    dropped = queue.put_back(batch[1:])  # 2 back in front of 3, 4, 5: one too many
    assert [p.stamp_ns for p in dropped] == [2]
    assert queue.put_back([]) == []
    batch, _ = queue.take(now_s=0.0, max_age_s=1.0, max_batch=8)
    assert [p.stamp_ns for p in batch] == [3, 4, 5]


def test_rate_limiter_lets_one_warning_through_per_period_and_counts_the_rest() -> None:
    limiter = RateLimiter(period_s=1.0)
    assert limiter.allow("x", 0.0) == 0
    assert limiter.allow("x", 0.5) is None
    assert limiter.allow("x", 0.6) is None
    assert limiter.allow("y", 0.6) == 0
    assert limiter.allow("x", 1.1) == 2


def test_observation_memory_gives_the_last_image_at_or_before_a_stamp() -> None:
    memory: ObservationMemory[str] = ObservationMemory(3)
    assert memory.at(5) is None
    for stamp in (10, 30, 20):  # one out of order: kept in stamp order
        memory.add(stamp, f"image {stamp}")
    assert memory.at(25) == ("image 20", True)
    assert memory.at(30) == ("image 30", True)
    assert memory.at(99) == ("image 30", True)  # a plan newer than every image: the newest
    assert memory.at(9) == ("image 30", False)  # older than every kept image: the newest, flagged
    memory.add(20, "image 20 again")  # the same stamp replaces
    assert memory.at(20) == ("image 20 again", True)
    memory.add(40, "image 40")  # the oldest leaves
    assert len(memory) == 3
    assert memory.at(15) == ("image 40", False)
    with pytest.raises(ValueError, match="size=0"):
        ObservationMemory(0)


def test_observation_memory_starts_over_when_the_cameras_clock_goes_back() -> None:
    # A simulator or a bag replay restarted: its images are older than every kept one. Dropping
    # them would leave the node predicting from the old run's last image until the clock passed it.
    memory: ObservationMemory[str] = ObservationMemory(3)
    for stamp in (50, 60, 70):
        memory.add(stamp, f"old {stamp}")
    memory.add(1, "new 1")
    assert len(memory) == 1
    assert memory.at(2) == ("new 1", True)
    memory.add(2, "new 2")
    assert memory.at(5) == ("new 2", True)
    # A restart into the kept window: more than REORDER_GAPS frame gaps behind the newest image
    # is a clock that went back, not an image that came late; the old run's images leave.
    window: ObservationMemory[str] = ObservationMemory(10)
    for stamp in range(50, 110, 10):
        window.add(stamp, f"old {stamp}")
    window.add(75, "late 75")  # 2.5 gaps behind: out of order, kept
    assert len(window) == 7
    window.add(60, "new 60")  # 4 gaps behind: the clock went back
    assert len(window) == 1
    assert window.at(95) == ("new 60", True)
    single: ObservationMemory[str] = ObservationMemory(1)  # 1: always the last image received
    single.add(70, "old")
    single.add(1, "new")
    assert single.at(99) == ("new", True)


def test_observation_memory_looks_up_a_batch_on_one_state() -> None:
    memory: ObservationMemory[str] = ObservationMemory(3)
    assert memory.at_each([1, 2]) == [None, None]
    memory.add(10, "a")
    memory.add(20, "b")
    assert memory.at_each([15, 25, 5]) == [("a", True), ("b", True), ("b", False)]
