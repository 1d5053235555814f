"""A rollout's time while another thread runs Python, at two interpreter switch intervals.

Run from the repository root: ``.venv/bin/python -m bench.switch_interval`` (``--help``).

The predictor node sets ``sys.setswitchinterval`` (its ``switch_interval_ms`` parameter) so that
its thread hand-offs do not wait for Python's 5 ms (docs/budgets.md). A shorter interval makes the
model's thread give up the GIL more often when another thread wants it; this measures what that
costs a rollout: the model predicts while a second thread runs ``--busy-ms`` of Python
``--rate`` times a second (a camera callback's worth), the intervals alternating ``--repeats``
times, and prints each one's median.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

from bench import positive_int, require_paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="dreamx_phi_ros/default_model")
    parser.add_argument("--intervals-ms", type=float, nargs=2, default=(5.0, 0.25))
    parser.add_argument("--repeats", type=positive_int, default=3, help="alternations of the intervals")
    parser.add_argument("--rollouts", type=positive_int, default=4, help="rollouts per interval per repeat")
    parser.add_argument("--busy-ms", type=float, default=3.0)
    parser.add_argument("--rate", type=float, default=30.0)
    parser.add_argument("--threads", type=positive_int, default=1, help="PyTorch CPU threads")
    args = parser.parse_args(argv)
    require_paths(parser, checkpoint=args.checkpoint)
    if not all(ms > 0 for ms in args.intervals_ms):
        parser.error(f"--intervals-ms {args.intervals_ms}: expected two intervals > 0")
    if not args.rate > 0 or not args.busy_ms >= 0:
        parser.error(f"--rate {args.rate}, --busy-ms {args.busy_ms}: expected a rate > 0 and a "
                     "busy time >= 0")

    import torch

    from model.predictor import Predictor

    torch.set_num_threads(args.threads)
    predictor = Predictor.from_checkpoint(args.checkpoint)
    height, width = predictor.image_size
    frames = predictor.max_frames
    frame = np.zeros((height, width, 3), np.uint8)
    poses, grippers = np.tile(np.eye(4), (2, frames, 1, 1)), np.zeros((2, frames))
    predictor.predict(frame, "pick up the cube", poses, grippers)  # warm-up
    stop = threading.Event()

    def busy() -> None:
        tick = time.perf_counter()
        while not stop.is_set():
            start = time.perf_counter()
            while time.perf_counter() - start < args.busy_ms / 1e3:
                sum(range(200))
            tick += 1.0 / args.rate  # --rate bursts a second, each burst included in its period
            time.sleep(max(0.0, tick - time.perf_counter()))

    thread = threading.Thread(target=busy, daemon=True)
    thread.start()
    before = sys.getswitchinterval()
    try:
        for _ in range(args.repeats):
            for interval in args.intervals_ms:
                sys.setswitchinterval(interval / 1e3)
                times = []
                for _ in range(args.rollouts):
                    start = time.perf_counter()
                    predictor.predict(frame, "pick up the cube", poses, grippers)
                    times.append(time.perf_counter() - start)
                print(f"switch interval {interval:g} ms: {frames}-frame rollout median "
                      f"{np.median(times) * 1e3:.1f} ms ({args.rollouts} rollouts)", flush=True)
    finally:
        stop.set()
        sys.setswitchinterval(before)


if __name__ == "__main__":
    main()
