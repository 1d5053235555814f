"""`dreamx-phi demo`: the main job on a sample bag, or (``--live``) the whole graph in one process.

Offline (default): ``dreamx-phi score`` on the shipped candidate-set sample bag, ending with the
report's path. Live: the simulator node (scripted episodes: its scripted policy is the planner,
publishing a plan every tick), the predictor node and a monitor on one ROS 2 graph for
``--seconds``; it prints what the predictor served and writes the last predicted filmstrip next
to the camera frame it started from.

The checkpoint is ``--checkpoint``, else the package's shipped default model when there is one.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any

from dreamx_phi_ros import shipped
from dreamx_phi_ros.errors import DreamXError

PACKAGE = Path(__file__).resolve().parent
SAMPLE_BAG_NAME = "transfer_cube_clean_seed0002_candidates"


def sample_bags_dir() -> Path:
    """bags/ of a source checkout, else the installed share/dreamx_phi_ros/bags."""
    checkout = PACKAGE.parent / "bags"
    if checkout.is_dir():
        return checkout
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("dreamx_phi_ros")) / "bags"
    except (ImportError, LookupError, OSError):  # no ament index (OSError: AMENT_PREFIX_PATH unset)
        return Path(sys.prefix) / "share" / "dreamx_phi_ros" / "bags"


SAMPLE_BAG = sample_bags_dir() / SAMPLE_BAG_NAME


class DemoError(DreamXError):
    """The demo cannot start (no sample bag, an output folder that exists)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--live", action="store_true",
                        help="simulator + predictor live on one ROS 2 graph instead of a bag")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help=f"model folder (default: {shipped.DEFAULT_MODEL}, the shipped model)")
    parser.add_argument("--bag", type=Path, default=SAMPLE_BAG, help="offline: bag to score")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default out/demo-<time>)")
    parser.add_argument("--seconds", type=float, default=20.0, help="live: how long to run")
    parser.add_argument("--camera", default=None,
                        help="camera (default: the one the model was trained on, `angle` where "
                             "it records none)")
    parser.add_argument("--task", default="transfer_cube", help="live: simulator task")


def checkpoint_of(args: argparse.Namespace) -> Path:
    if args.checkpoint is not None:
        return Path(args.checkpoint)
    return shipped.default_model("pass --checkpoint FOLDER")


def run(args: argparse.Namespace) -> int:
    checkpoint = checkpoint_of(args)
    out = Path(args.out or Path("out") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}")
    if args.live:
        from dreamx_phi_ros.trained_on import camera_of

        return run_live(checkpoint, out, seconds=args.seconds,
                        camera=camera_of(checkpoint, args.camera), task=args.task)
    from dreamx_phi_ros.scoring import score

    if not Path(args.bag).is_dir():
        raise DemoError(f"sample bag {args.bag} not found; pass --bag BAG")
    # The scorer's own parser gives every option the demo does not set its default.
    parser = argparse.ArgumentParser(prog="dreamx-phi demo")
    score.add_arguments(parser)
    chosen = [str(args.bag), "--checkpoint", str(checkpoint), "--out", str(out), "--limit", "4",
              "--threads", "1"] + ([] if args.camera is None else ["--camera", args.camera])
    return score.run(parser.parse_args(chosen))


def run_live(checkpoint: Path, out: Path, *, seconds: float, camera: str, task: str) -> int:
    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from dreamx_phi_ros.launch_spec import LIVE_PREDICTOR
    from dreamx_phi_ros.predictor import output
    from dreamx_phi_ros.predictor.api import load_predictor
    from dreamx_phi_ros.predictor.node import PredictorNode, make_executor, qos_profile
    from dreamx_phi_ros.predictor.spinning import SpinThread
    from dreamx_phi_ros.scoring import report
    from dreamx_phi_ros.sim.node import make_node
    from dreamx_phi_ros.trained_on import frame_period_for, trained_on_of

    if out.exists():
        raise DemoError(f"output folder {out} exists already; choose another --out")
    # One torch thread, the node's default (`threads: 1`; docs/budgets.md): the node is handed
    # this predictor, so its own parameter never sets them.
    predictor = load_predictor(str(checkpoint), device="cpu", dtype="float32", threads=1)
    height, width = predictor.image_size
    # The simulator reads its parameters from the global ROS arguments; its plans are one model
    # window (pose 0 + plan_horizon poses) at the model's frame period, as `live_specs` sets them.
    period = frame_period_for(trained_on_of(predictor))
    rclpy.init(args=["demo", "--ros-args", "-p", f"task:={task}", "-p", f"cameras:=[{camera}]",
                     "-p", f"height:={height * 2}", "-p", f"width:={width * 2}",
                     "-p", f"plan_period:={period!r}",
                     "-p", f"plan_horizon:={int(predictor.max_frames) - 1}"])
    try:
        sim = make_node()
        remap = ["--ros-args", "-r",
                 f"observation/image/compressed:=observation/{camera}/image/compressed"]
        node = PredictorNode(predictor=predictor, cli_args=remap, parameter_overrides=[
            Parameter("image_transport", value="compressed"),
            *(Parameter(name, value=value) for name, value in LIVE_PREDICTOR.items())])
        monitor = Node("demo_monitor")
        last: dict[str, Any] = {}
        lock = threading.Lock()

        def on_strip(msg: Image) -> None:
            with lock:
                last["strip"] = msg

        def on_status(msg: DiagnosticStatus) -> None:
            with lock:
                last.setdefault("statuses", []).append(output.status_values(msg))

        monitor.create_subscription(Image, "prediction/filmstrip", on_strip,
                                    qos_profile("reliable", 8))
        monitor.create_subscription(DiagnosticStatus, "prediction/rollout", on_status,
                                    qos_profile("reliable", 64))
        executor = make_executor(node)  # the node's own, as `ros2 run` spins it
        executor.add_node(monitor)
        spinner = SpinThread(executor).start()
        # The simulator renders with an OpenGL context bound to the thread that made it: spin
        # it here, on its own executor.
        sim_executor = SingleThreadedExecutor()
        sim_executor.add_node(sim)
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and rclpy.ok():
            sim_executor.spin_once(timeout_sec=0.05)
        sim_executor.shutdown(timeout_sec=5)
        node.close()
        spinner.stop(timeout_s=10.0)
        values = node.diagnostics_values()
        with lock:
            strip, statuses = last.get("strip"), list(last.get("statuses", []))
        for each in (monitor, node, sim):
            each.destroy_node()
    finally:
        rclpy.try_shutdown()
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    served = [s for s in statuses if "latency_ms" in s]
    try:
        if strip is not None:
            frames = int(served[-1]["frames"]) if served else int(predictor.max_frames)
            report.write_png(tmp / "last_rollout.png", report.contact_sheet(
                np.array(output.filmstrip_frames(strip, frames))))
        report.write_json(tmp / "summary.json", {"seconds": seconds,
                                                 "checkpoint": str(checkpoint),
                                                 "diagnostics": values, "rollouts": served})
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(live_summary(seconds, values, out))
    return 0


def live_summary(seconds: float, values: dict[str, Any], out: Path) -> str:
    """The live demo's closing line: the plans received, served, dropped (by reason) and still
    queued when the demo stopped. On the simulator's graph, where no plan is partial, invalid
    or failed by the model, they add up to the plans received."""
    drops = ", ".join(f"{reason} {values.get(f'plans_dropped_{reason}', 0)}"
                      for reason in ("stale", "overflow", "partial", "invalid", "no_image"))
    return (f"live for {seconds:.0f} s: {values['plans_received']} plans received, "
            f"{values['rollouts_served']} rollouts served (latency p50 "
            f"{values['latency_p50_ms']} ms), dropped: {drops}; still queued at the end "
            f"{values.get('queued_plans', 0)}; output: {out}")
