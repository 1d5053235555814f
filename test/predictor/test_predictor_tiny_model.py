"""The predictor node serving the real model (``tiny`` preset, random weights, saved and loaded).

The node loads the checkpoint through its ``checkpoint`` parameter, exactly as `ros2 run` does;
its frames are compared with the same model called directly, so the test checks that the node
feeds the model the observation, instruction and plan it received.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from predictor_graph import Probe, connect, rgb_message, ros_graph, wait_for
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image
from std_msgs.msg import String

from dreamx_phi_ros.predictor import output
from dreamx_phi_ros.predictor.node import PredictorNode

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    path = tmp_path_factory.mktemp("tiny") / "checkpoint"
    save_checkpoint(path, build_model(preset("tiny"), seed=0))
    return path


# Once marked slow because it hung in about one fresh-clone suite run in four, in native code
# (no Python frame visible to py-spy). That was before the node and the test graph waited for
# running callbacks before shutting their executor down (dreamx_phi_ros.predictor.spinning);
# since then it passed 30 runs alone and 24 whole-suite runs in a row, so it runs with the suite
# again. pytest-timeout ends a hung run, and its stack dump names where.
def test_node_serves_the_tiny_model_and_batches_a_burst(checkpoint: Path) -> None:
    from model.predictor import Predictor

    reference = Predictor.from_checkpoint(checkpoint)
    height, width = reference.image_size
    horizon = 5

    def factory(context: Context) -> PredictorNode:
        return PredictorNode(context=context, parameter_overrides=[
            Parameter("checkpoint", value=str(checkpoint)),
            Parameter("image_qos", value="reliable")])

    with ros_graph(factory, Probe) as (node, probe):
        assert node.model_name == "tiny"
        connect(probe)
        probe.instruction.publish(String(data="pick up the cube"))
        image = rgb_message(7_000, 0, height=height, width=width)
        pixels = np.random.default_rng(1).integers(0, 255, (height, width, 3), dtype=np.uint8)
        image.data = pixels.tobytes()
        probe.camera.publish(image)
        wait_for(lambda: node.counters.get("images_received") == 1, what="the image")
        xs = [0.01 * k for k in range(horizon)]
        probe.send_plan(7_000, xs)
        wait_for(lambda: len(probe.completed()) == 1, timeout_s=60, what="the first rollout")
        # While the model works on the first of four plans, the other three queue up.
        for i in range(1, 5):
            probe.send_plan(7_000 + i, [0.02 * i * k for k in range(horizon)])
        wait_for(lambda: len(probe.completed()) == 5, timeout_s=120, what="five rollouts")
        wait_for(lambda: len(probe.strips) == 5 and len(probe.frames) == 5 * horizon,
                 what="all frames")
        with probe.lock:
            frames, strips = list(probe.frames), {output.stamp_ns_of(s): s for s in probe.strips}
        done = {int(d["plan_stamp_ns"]): d for d in probe.completed()}

    first = [f for f in frames[:horizon]]
    assert [output.stamp_ns_of(f) for f in first] == [7_000 + k * 100_000_000
                                                      for k in range(horizon)]
    assert {f.header.frame_id for f in frames} == {"top_optical"}
    assert max(int(d["batch_size"]) for d in done.values()) >= 2
    assert node.counters.get("predict_calls") < 5

    poses = np.tile(np.eye(4), (2, horizon, 1, 1))
    grippers = np.full((2, horizon), 0.5)
    poses[0, :, 0, 3] = xs
    expected = reference.predict(pixels, "pick up the cube", poses, grippers, seed=0)
    served = output.filmstrip_frames(strips[7_000], horizon)
    assert served.shape == (horizon, height, width, 3)
    assert np.abs(served.astype(int) - expected.astype(int)).max() <= 1
    per_frame = np.stack([np.frombuffer(bytes(f.data), np.uint8).reshape(height, width, 3)
                          for f in first])
    assert np.array_equal(per_frame, served)
    # A batched plan equals the model's own answer for that plan.
    poses[0, :, 0, 3] = [0.02 * 3 * k for k in range(horizon)]
    expected = reference.predict(pixels, "pick up the cube", poses, grippers, seed=0)
    batched = output.filmstrip_frames(strips[7_003], horizon)
    assert np.abs(batched.astype(int) - expected.astype(int)).max() <= 1


@pytest.mark.slow
def test_launched_node_with_the_shipped_params_file_serves_a_client(checkpoint: Path) -> None:
    """`python -m dreamx_phi_ros.predictor.node --ros-args --params-file config/predictor.yaml`
    (what the `predictor` launcher runs), a PredictorClient, then SIGTERM."""
    import os
    import signal
    import subprocess
    import sys

    from rclpy.node import Node

    from dreamx_phi_ros.predictor.client import PlanRequest, PredictorClient
    from dreamx_phi_ros.predictor.node import qos_profile

    root = Path(__file__).resolve().parents[2]
    process = subprocess.Popen(
        [sys.executable, "-m", "dreamx_phi_ros.predictor.node", "--ros-args", "--params-file",
         str(root / "config" / "predictor.yaml"), "-p", f"checkpoint:={checkpoint}",
         "-p", "image_qos:=reliable"],
        cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, stderr=subprocess.PIPE, text=True)
    try:
        with PredictorClient(timeout_s=90) as client:
            client.wait_for_predictor(timeout_s=90, arms=("left", "right"))

            def camera_factory(context: Context) -> Node:
                return Node("camera", context=context)

            with ros_graph(camera_factory) as (camera,):
                publisher = camera.create_publisher(Image, "observation/image",
                                                    qos_profile("reliable", 5))
                wait_for(lambda: publisher.get_subscription_count() > 0, timeout_s=30,
                         what="camera discovery")
                publisher.publish(rgb_message(5_000, 90, height=64, width=64))
                time.sleep(0.5)
                horizon = 4
                poses = np.tile(np.eye(4), (horizon, 1, 1))
                rollout = client.predict(PlanRequest(
                    poses={"left": poses, "right": poses},
                    grippers={"left": np.zeros(horizon), "right": np.zeros(horizon)},
                    stamp_ns=5_000), timeout_s=90)
        assert rollout.frames.shape == (horizon, 32, 32, 3)
        assert rollout.info["frame_id"] == "top_optical"
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, stderr
    assert "shut down cleanly" in stderr
