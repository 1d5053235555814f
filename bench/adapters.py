"""Microseconds per message conversion at camera size (480x640) and per 64-pose PoseArray.

Run from the repository root: ``.venv/bin/python -m bench.adapters`` (``--repeat N`` for more
samples). Prints the median and the best of the timed runs; messages are rclpy ones.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bench import positive_int
from msg_adapters.compressed import array_to_compressed, compressed_to_array
from msg_adapters.image import array_to_image, image_to_array
from msg_adapters.pose import compose, matrices_to_posearray, posearray_to_matrices


def _time_us(fn: Callable[[], Any], repeat: int) -> tuple[float, float]:
    fn()  # warm-up
    samples = []
    for _ in range(repeat):
        start = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - start) / 1e3)
    return statistics.median(samples), min(samples)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=positive_int, default=200,
                        help="timed runs per conversion; a tenth of it (at least 20) for jpeg and png")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640]
    frame = np.stack([xx % 256, yy % 256, (xx + yy) % 256], axis=-1).astype(np.uint8)
    frame = np.clip(frame.astype(int) + rng.integers(-8, 8, frame.shape), 0, 255).astype(np.uint8)
    raw = array_to_image(frame, "rgb8")
    jpeg = array_to_compressed(frame, "jpeg")
    png = array_to_compressed(frame, "png")
    q = rng.normal(size=(64, 4))
    poses = compose(rng.normal(size=(64, 3)), q / np.linalg.norm(q, axis=1, keepdims=True))
    pose_array = matrices_to_posearray(poses)
    cases: dict[str, Callable[[], Any]] = {
        "raw Image -> array": lambda: image_to_array(raw),
        "array -> raw Image": lambda: array_to_image(frame, "rgb8"),
        "jpeg CompressedImage -> array": lambda: compressed_to_array(jpeg),
        "array -> jpeg CompressedImage": lambda: array_to_compressed(frame, "jpeg"),
        "png CompressedImage -> array": lambda: compressed_to_array(png),
        "array -> png CompressedImage": lambda: array_to_compressed(frame, "png"),
        "PoseArray(64) -> (64,4,4)": lambda: posearray_to_matrices(pose_array),
        "(64,4,4) -> PoseArray(64)": lambda: matrices_to_posearray(poses),
    }
    codec_repeat = max(20, args.repeat // 10)
    print(f"480x640 rgb8 frames; {args.repeat} runs each ({codec_repeat} for jpeg and png); "
          "microseconds (median / best)")
    for name, fn in cases.items():
        repeat = args.repeat if "png" not in name and "jpeg" not in name else codec_repeat
        median, best = _time_us(fn, repeat)
        print(f"  {name:<32} {median:>10.1f} / {best:>10.1f}")
    out = image_to_array(raw)
    shared = np.shares_memory(out, np.frombuffer(memoryview(raw.data).cast("B"), dtype=np.uint8))
    print(f"raw Image -> array is a view of the message buffer (no copy): {shared}")


if __name__ == "__main__":
    main()
