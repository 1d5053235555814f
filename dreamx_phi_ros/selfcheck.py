"""`dreamx-phi selfcheck`: round-trip every message adapter through real serialisation.

Each check builds a message from arrays, serialises it to CDR bytes (with rclpy's serialiser for
rclpy messages, with the rosbags typestore for bag messages), deserialises it, converts it back
and compares. It needs no model and no ROS graph, so it is a quick health check of an install.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from msg_adapters.compressed import array_to_compressed, compressed_to_array
from msg_adapters.flavour import FLAVOURS, Flavour
from msg_adapters.image import array_to_image, image_to_array
from msg_adapters.joints import arrays_to_jointtrajectory, jointtrajectory_to_arrays
from msg_adapters.pose import compose, matrices_to_posearray, posearray_to_matrices
from msg_adapters.text import instruction_to_string, string_to_instruction


def _wire(msg: Any, flavour: Flavour) -> Any:
    if flavour == "rosbags":
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_JAZZY)
        return store.deserialize_cdr(store.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


def _checks(rng: np.random.Generator) -> dict[str, Callable[[Flavour], bool]]:
    frame = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = rng.integers(0, 5000, (48, 64), dtype=np.uint16)
    q = rng.normal(size=(16, 4))
    poses = compose(rng.normal(size=(16, 3)), q / np.linalg.norm(q, axis=1, keepdims=True))
    grippers = rng.uniform(0, 1, (16, 2))
    times = np.arange(16) * 0.1
    return {
        "Image rgb8": lambda f: np.array_equal(
            image_to_array(_wire(array_to_image(frame, "rgb8", flavour=f), f)), frame),
        "Image 16UC1": lambda f: np.array_equal(
            image_to_array(_wire(array_to_image(depth, "16UC1", flavour=f), f)), depth),
        "CompressedImage png": lambda f: np.array_equal(
            compressed_to_array(_wire(array_to_compressed(frame, "png", flavour=f), f)), frame),
        "CompressedImage png 16-bit": lambda f: np.array_equal(
            compressed_to_array(_wire(array_to_compressed(depth, "png", flavour=f), f)), depth),
        "CompressedImage jpeg": lambda f: compressed_to_array(
            _wire(array_to_compressed(frame, "jpeg", flavour=f), f)).shape == frame.shape,
        "PoseArray": lambda f: np.allclose(
            posearray_to_matrices(_wire(matrices_to_posearray(poses, flavour=f), f)), poses,
            atol=1e-12),
        "JointTrajectory": lambda f: np.array_equal(
            jointtrajectory_to_arrays(_wire(arrays_to_jointtrajectory(
                ["left", "right"], grippers, times, flavour=f), f))[1], grippers),
        "String": lambda f: string_to_instruction(
            _wire(instruction_to_string("transfer the cube", flavour=f), f)) == "transfer the cube",
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=_seed, default=0, help="seed of the random test data")


def _seed(text: str) -> int:
    """A non-negative integer (numpy's generators refuse negative seeds)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a non-negative integer")
    return value


def run(args: argparse.Namespace) -> int:
    failures = 0
    start = time.perf_counter()
    checks = _checks(np.random.default_rng(args.seed))
    for name, check in checks.items():
        for flavour in FLAVOURS:
            ok = check(flavour)
            failures += not ok
            print(f"{'ok  ' if ok else 'FAIL'} {name:<28} {flavour}")
    total = len(checks) * len(FLAVOURS)
    elapsed = time.perf_counter() - start
    print(f"selfcheck: {total - failures}/{total} adapter round trips passed in {elapsed:.2f} s")
    return 1 if failures else 0


def main(argv: Sequence[str] | None = None) -> int:
    """`ros2 run dreamx_phi_ros selfcheck` and `python -m dreamx_phi_ros.selfcheck`."""
    parser = argparse.ArgumentParser(prog="selfcheck", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
