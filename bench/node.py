"""Predictor node overhead (plan in -> rollout out, minus model time) and a bounded load run.

Run from the repository root: ``.venv/bin/python -m bench.node`` (``--help`` for options).

1. Overhead: ``--plans`` plans sent one at a time (the next after the previous completed, the
   planner blocked on a condition variable meanwhile; a plan the node drops is counted apart),
   480x640 camera, horizon ``--frames``. The node's own figure is its ``latency_ms - model_ms`` (last
   plan part taken -> completion published, minus the model call); end-to-end adds the planner
   side (publishing the parts -> the completion notice received through DDS), minus model time.
2. Load: a 30 Hz camera (480x640 rgb8) and 10 Hz plans for ``--seconds``, published from a
   process of their own (`bench.node_feeder`), as a camera driver and a planner are; prints
   p50/p99 of the node's latency, rollouts served, plans dropped by reason, and this process's
   RSS at start, before the load and every 10 s.

The model is a fixed-latency stand-in (``--model-ms``, output at the model size ``--size``), so
the figures are the node's, not the model's; ``--checkpoint`` serves a real model instead.
The node and the overhead run's planner share this process (one ROS 2 graph, localhost, on the
domain in ROS_DOMAIN_ID), each on its own executor and thread: the node on the one `ros2 run`
gives it (``--multi-threaded N`` for a MultiThreadedExecutor instead); the load comes from the
feeder process, so the RSS is the node's.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import random
import subprocess
import sys
import threading
import time

import numpy as np
import numpy.typing as npt

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))


class FixedLatencyModel:
    """Stand-in with the Predictor API: sleeps ``delay_s`` per call and returns grey frames."""

    def __init__(self, delay_s: float, size: tuple[int, int], max_frames: int) -> None:
        self.delay_s, self._size, self._max = delay_s, size, max_frames

    @property
    def image_size(self) -> tuple[int, int]:
        return self._size

    @property
    def max_frames(self) -> int:
        return self._max

    @property
    def name(self) -> str:
        return f"fixed-latency-{self.delay_s * 1e3:.0f}ms"

    def predict(self, frame: npt.NDArray[np.uint8], instruction: str,
                poses: npt.NDArray[np.float64], grippers: npt.NDArray[np.float64], *,
                seed: int = 0, steps: int | None = None) -> npt.NDArray[np.uint8]:
        time.sleep(self.delay_s)
        return np.full((poses.shape[1], *self._size, 3), 128, np.uint8)

    def predict_many(self, frame: npt.NDArray[np.uint8], instruction: str,
                     poses: npt.NDArray[np.float64], grippers: npt.NDArray[np.float64], *,
                     seed: int = 0, steps: int | None = None) -> npt.NDArray[np.uint8]:
        time.sleep(self.delay_s)
        return np.full((poses.shape[0], poses.shape[2], *self._size, 3), 128, np.uint8)


def rss_mib() -> float:
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=50, help="plans in the overhead run")
    parser.add_argument("--seconds", type=float, default=20.0, help="length of the load run")
    parser.add_argument("--frames", type=int, default=17, help="plan horizon T")
    parser.add_argument("--model-ms", type=float, default=50.0, help="stand-in model latency")
    parser.add_argument("--size", type=int, nargs=2, default=(96, 128), metavar=("H", "W"))
    parser.add_argument("--checkpoint", default="", help="serve this model instead")
    parser.add_argument("--switch-interval-ms", type=float, default=None, metavar="MS",
                        help="the node's switch_interval_ms parameter (the interpreter's thread "
                             "switch interval; 0 leaves Python's 5 ms); default: the node's")
    parser.add_argument("--overhead-only", action="store_true", help="skip the load run")
    parser.add_argument("--jpeg", action="store_true",
                        help="the camera sends JPEG (image_transport: compressed), which the "
                             "node decodes in its executor's thread")
    parser.add_argument("--multi-threaded", type=int, default=0, metavar="N",
                        help="spin the node on a MultiThreadedExecutor of N threads instead of "
                             "its own executor (the node's before; docs/budgets.md)")
    args = parser.parse_args(argv)
    if args.plans < 1:
        parser.error(f"--plans {args.plans}: expected an int >= 1")
    if not args.overhead_only and not args.seconds > 0:
        parser.error(f"--seconds {args.seconds}: expected a load run > 0 s (or --overhead-only)")
    if args.frames < 2:
        parser.error(f"--frames {args.frames}: expected a plan horizon >= 2")
    if not args.model_ms >= 0 or min(args.size) < 1:
        parser.error(f"--model-ms {args.model_ms:g}, --size {args.size[0]} {args.size[1]}: expected a "
                     "latency >= 0 and a size of at least 1x1")
    if args.checkpoint and not os.path.exists(args.checkpoint):
        parser.error(f"--checkpoint {args.checkpoint}: no such file or folder")
    if args.multi_threaded < 0:
        parser.error(f"--multi-threaded {args.multi_threaded}: expected a thread count >= 1 "
                     "(0: the node's own executor)")

    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from geometry_msgs.msg import PoseArray
    from rclpy.context import Context
    from rclpy.executors import Executor, MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CompressedImage, Image
    from trajectory_msgs.msg import JointTrajectory

    from bench.node_feeder import jpeg_frame, plan_messages
    from dreamx_phi_ros.predictor.api import PredictorLike, load_predictor
    from dreamx_phi_ros.predictor.node import PredictorNode, make_executor, qos_profile
    from dreamx_phi_ros.predictor.output import status_values
    from dreamx_phi_ros.predictor.spinning import SpinThread
    from msg_adapters.compressed import array_to_compressed
    from msg_adapters.header import make_header
    from msg_adapters.image import array_to_image

    rss_start = rss_mib()
    model: PredictorLike = (
        load_predictor(args.checkpoint, device="cpu", dtype="float32") if args.checkpoint
        else FixedLatencyModel(args.model_ms / 1e3, tuple(args.size), args.frames)
    )
    horizon = min(args.frames, int(model.max_frames))
    context = Context()
    rclpy.init(context=context)
    overrides = [Parameter("image_qos", value="reliable"), Parameter("max_plan_age", value=1.0),
                 Parameter("image_transport", value="compressed" if args.jpeg else "raw")]
    if args.switch_interval_ms is not None:
        overrides.append(Parameter("switch_interval_ms", value=float(args.switch_interval_ms)))
    node = PredictorNode(predictor=model, context=context, parameter_overrides=overrides)
    bench = Node("bench", context=context)
    camera = (bench.create_publisher(CompressedImage, "observation/image/compressed",
                                     qos_profile("reliable", 2)) if args.jpeg
              else bench.create_publisher(Image, "observation/image", qos_profile("reliable", 2)))
    plan_qos = qos_profile("reliable", 64)
    arms = {a: bench.create_publisher(PoseArray, f"plan/{a}", plan_qos) for a in ("left", "right")}
    gripper = bench.create_publisher(JointTrajectory, "plan/gripper", plan_qos)
    done: dict[int, tuple[float, dict[str, str]]] = {}
    lock = threading.Lock()
    arrived = threading.Condition(lock)

    def on_status(msg: DiagnosticStatus) -> None:
        values = status_values(msg)
        with lock:
            done[int(values["plan_stamp_ns"])] = (time.perf_counter(), values)
            arrived.notify_all()

    bench.create_subscription(DiagnosticStatus, "prediction/rollout", on_status,
                              qos_profile("reliable", 256))
    # The node on the executor `ros2 run` gives it; the planner on one of its own, as a planner
    # in another process has.
    if args.multi_threaded:
        node_executor: Executor = MultiThreadedExecutor(num_threads=args.multi_threaded,
                                                        context=context)
        node_executor.add_node(node)
    else:
        node_executor = make_executor(node)
    planner_executor = SingleThreadedExecutor(context=context)
    planner_executor.add_node(bench)
    spun_on = (f"node on a {args.multi_threaded}-thread MultiThreadedExecutor" if args.multi_threaded
               else f"node on {type(node_executor).__name__}")
    spinners = [SpinThread(node_executor, name="node").start(),
                SpinThread(planner_executor, name="planner").start()]
    while gripper.get_subscription_count() == 0 or camera.get_subscription_count() == 0:
        time.sleep(0.01)
    frame = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    last_stamp = [0]

    def send_image() -> None:
        header = make_header(time.time_ns(), "cam", "rclpy")
        camera.publish(array_to_compressed(jpeg_frame(), "jpeg", header=header) if args.jpeg
                       else array_to_image(frame, "rgb8", header=header))

    def send_plan() -> int:
        # stamped now, as a planner planning from the newest image stamps its plan
        stamp = last_stamp[0] = max(time.time_ns(), last_stamp[0] + 1)
        arm, grip = plan_messages(horizon, 0.1, stamp)
        for publisher in arms.values():
            publisher.publish(arm)
        gripper.publish(grip)
        return stamp

    send_image()
    time.sleep(0.5)
    # 1. Overhead, one plan at a time.
    node_overhead, end_to_end, queued, after_model = [], [], [], []
    dropped: dict[str, int] = {}
    for _ in range(args.plans):
        sent = time.perf_counter()
        stamp = send_plan()
        # Block as a planner waiting on its future would: polling here took the GIL from the
        # node's threads thousands of times a second.
        with lock:
            if not arrived.wait_for(functools.partial(done.__contains__, stamp), timeout=30.0):
                raise SystemExit(f"no rollout for plan {stamp} within 30 s")
            received, values = done[stamp]
        if "model_ms" not in values:  # a drop notice
            dropped[values.get("reason", "?")] = dropped.get(values.get("reason", "?"), 0) + 1
            continue
        model_ms = float(values["model_ms"])
        node_overhead.append(float(values["latency_ms"]) - model_ms)
        queued.append(float(values["queue_ms"]))
        after_model.append(node_overhead[-1] - queued[-1])
        end_to_end.append((received - sent) * 1e3 - model_ms)
    if not node_overhead:
        raise SystemExit(f"every one of the {args.plans} plans was dropped by the node: {dropped}")
    print(f"overhead ({len(node_overhead)} plans, T={horizon}, {model.name}, {spun_on}, switch interval "
          f"{sys.getswitchinterval() * 1e3:g} ms, "
          f"{model.image_size[0]}x{model.image_size[1]} output): node p50 "
          f"{np.percentile(node_overhead, 50):.2f} ms, p99 {np.percentile(node_overhead, 99):.2f}"
          f" ms; end-to-end minus model p50 {np.percentile(end_to_end, 50):.2f} ms, p99 "
          f"{np.percentile(end_to_end, 99):.2f} ms (budget 5 ms)"
          + (f"; dropped by the node, not counted: {dropped}" if dropped else ""))
    print(f"  of the node's: plan taken -> model called p50 {np.percentile(queued, 50):.2f} ms, "
          f"p99 {np.percentile(queued, 99):.2f} ms; model returned -> completion published p50 "
          f"{np.percentile(after_model, 50):.2f} ms, p99 {np.percentile(after_model, 99):.2f} ms")

    if not args.overhead_only:
        # 2. Load: 30 Hz camera, 10 Hz plans, from the feeder process.
        before = node.counters.snapshot()
        first = len(done)
        rss_load = rss_mib()
        feeder = subprocess.Popen(
            [sys.executable, "-m", "bench.node_feeder", "--seconds", str(args.seconds),
             "--horizon", str(horizon),
             *(["--jpeg"] if args.jpeg else [])],
            stdout=subprocess.PIPE, text=True, env=os.environ.copy())
        rss_samples = []
        while True:
            try:
                out, _ = feeder.communicate(timeout=10.0)
                break
            except subprocess.TimeoutExpired:
                rss_samples.append(round(rss_mib()))
        if feeder.returncode != 0:
            raise SystemExit(f"the feeder failed (exit status {feeder.returncode})")
        fed = json.loads(out.strip().splitlines()[-1])
        sent_plans = int(fed["plans"])
        time.sleep(1.5)
        after = node.counters.snapshot()
        with lock:
            latencies = [float(v["latency_ms"]) for _, v in list(done.values())[first:]
                         if "latency_ms" in v]
        delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
        drops = {k: v for k, v in delta.items() if k.startswith("dropped_") and v}
        encoding = "jpeg" if args.jpeg else "rgb8"
        # plans still queued or in the model when the load stops (a model slower than 10 Hz)
        open_plans = sent_plans - delta.get("rollouts_served", 0) - sum(drops.values())
        print(f"load ({args.seconds:.0f} s, 30 Hz 480x640 {encoding} camera, 10 Hz plans, "
              f"{model.name}, {spun_on}): "
              f"{delta.get('images_received', 0)} of {fed['images']} images, {sent_plans} plans sent, "
              f"{delta.get('rollouts_served', 0)} served, drops {drops or 'none'}"
              + (f", {open_plans} neither served nor dropped by the end" if open_plans else "")
              + (f", latency p50 {np.percentile(latencies, 50):.1f} ms, p99 "
                 f"{np.percentile(latencies, 99):.1f} ms" if latencies else ", no rollout served")
              + f"; RSS {rss_start:.0f} MiB at start, {rss_load:.0f} MiB before the load run, "
              f"{rss_mib():.0f} MiB at the end (every 10 s: {rss_samples})")
    node.close()
    for spinner in spinners:
        spinner.stop(timeout_s=10.0)
    node.destroy_node()
    bench.destroy_node()
    rclpy.try_shutdown(context=context)


if __name__ == "__main__":
    main()
