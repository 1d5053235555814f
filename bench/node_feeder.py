"""The load of `bench.node`, from a process of its own: a camera and a planner at fixed rates.

Run by `bench.node` (``python -m bench.node_feeder --seconds S``): publishes 480x640 rgb8 images
on ``observation/image`` (``--jpeg``: JPEG on ``observation/image/compressed``) at
``--camera-hz`` and complete plans (``plan/left``, ``plan/right``, ``plan/gripper``) at
``--plan-hz`` for ``--seconds`` once the predictor has subscribed, then prints one JSON line:
images and plans sent. Images and plans are stamped with the wall clock, as a camera driver and
a planner planning from the newest image stamp theirs (a plan 1 ns after the last if the clock
has not moved), so the node predicts each plan from the last image at or before it.

A robot's camera driver and planner are other processes than the predictor. Published from
the predictor's own process, the camera takes Python time (and the GIL) from the node: in one
measurement, 16 of 149 plans lost a part for more than ``plan_timeout``, and none of 150 when the
same load came from this process.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
import numpy.typing as npt


def plan_messages(horizon: int, period_s: float, stamp_ns: int) -> tuple[Any, Any]:
    """One plan's parts, stamped ``stamp_ns``: the PoseArray both arms publish (a 10 cm move
    along x) and the gripper JointTrajectory (both half open)."""
    from msg_adapters.header import make_header
    from msg_adapters.joints import arrays_to_jointtrajectory
    from msg_adapters.pose import matrices_to_posearray

    poses = np.tile(np.eye(4), (horizon, 1, 1))
    poses[:, 0, 3] = np.linspace(0.0, 0.1, horizon)
    arm = matrices_to_posearray(poses, header=make_header(stamp_ns, "world", "rclpy"),
                                flavour="rclpy")
    gripper = arrays_to_jointtrajectory(["left", "right"], np.full((horizon, 2), 0.5),
                                        np.arange(horizon) * period_s, stamp_ns=stamp_ns,
                                        frame_id="world")
    return arm, gripper


def jpeg_frame() -> npt.NDArray[np.uint8]:
    """A 480x640 frame that compresses as a camera's does (smooth shading, a little noise),
    not as the raw load's random pixels, which JPEG cannot compress."""
    rows, cols = np.mgrid[0:480, 0:640]
    rgb = np.stack([rows * 255 / 479, cols * 255 / 639, (rows + cols) * 255 / 1118], axis=-1)
    noise = np.random.default_rng(0).normal(0.0, 4.0, rgb.shape)
    return np.clip(rgb + noise, 0, 255).astype(np.uint8)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--camera-hz", type=float, default=30.0)
    parser.add_argument("--plan-hz", type=float, default=10.0)
    parser.add_argument("--horizon", type=int, default=17, help="poses per plan")
    parser.add_argument("--wait", type=float, default=30.0,
                        help="seconds to wait for the predictor's subscriptions")
    parser.add_argument("--jpeg", action="store_true",
                        help="publish JPEG CompressedImage on observation/image/compressed")
    args = parser.parse_args(argv)
    if args.camera_hz <= 0 or args.plan_hz <= 0 or args.horizon < 1:
        parser.error("--camera-hz and --plan-hz must be > 0 and --horizon >= 1")
    if not args.seconds > 0 or not args.wait >= 0:
        parser.error(f"--seconds {args.seconds}, --wait {args.wait}: expected a run > 0 s and a "
                     "wait >= 0 s")

    import rclpy
    from geometry_msgs.msg import PoseArray
    from rclpy.node import Node
    from sensor_msgs.msg import CompressedImage, Image
    from trajectory_msgs.msg import JointTrajectory

    from dreamx_phi_ros.predictor.node import qos_profile
    from msg_adapters.compressed import array_to_compressed
    from msg_adapters.header import make_header
    from msg_adapters.image import array_to_image

    rclpy.init()
    node = Node("bench_feeder")
    camera = (node.create_publisher(CompressedImage, "observation/image/compressed",
                                    qos_profile("reliable", 2)) if args.jpeg
              else node.create_publisher(Image, "observation/image", qos_profile("reliable", 2)))
    plan_qos = qos_profile("reliable", 64)
    arms = [node.create_publisher(PoseArray, f"plan/{a}", plan_qos) for a in ("left", "right")]
    gripper = node.create_publisher(JointTrajectory, "plan/gripper", plan_qos)
    deadline = time.monotonic() + args.wait
    while gripper.get_subscription_count() == 0 or camera.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            raise SystemExit(f"no predictor subscribed to {camera.topic_name} and "
                             f"{gripper.topic_name} within {args.wait} s")
        time.sleep(0.01)

    # A raw frame is built for every publish, as a driver fills a new one; the JPEG is encoded
    # once and stamped again (the encode is a camera driver's cost, not the node's).
    frame = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    jpeg = array_to_compressed(jpeg_frame(), "jpeg", frame_id="cam") if args.jpeg else None
    stamp, images, plans = 0, 0, 0
    started = time.perf_counter()
    next_image = next_plan = started
    while (now := time.perf_counter()) - started < args.seconds:
        if now >= next_image:
            header = make_header(time.time_ns(), "cam", "rclpy")
            if jpeg is not None:
                jpeg.header = header
                camera.publish(jpeg)
            else:
                camera.publish(array_to_image(frame, "rgb8", header=header))
            images += 1
            next_image += 1 / args.camera_hz
        if now >= next_plan:
            stamp = max(time.time_ns(), stamp + 1)
            arm, grip = plan_messages(args.horizon, 1 / args.plan_hz, stamp)
            for publisher in arms:
                publisher.publish(arm)
            gripper.publish(grip)
            plans += 1
            next_plan += 1 / args.plan_hz
        time.sleep(max(0.0, min(next_image, next_plan) - time.perf_counter()))
    print(json.dumps({"images": images, "plans": plans}), flush=True)
    time.sleep(1.0)  # let reliable deliveries finish before the publishers go away
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
