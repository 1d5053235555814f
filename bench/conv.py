"""Two CPU kernels for the same rollout, in one process, alternating.

    python -m bench.conv                          # 3D convolutions: PyTorch's own vs oneDNN's
    python -m bench.conv --kernel norm            # the VAE's RMS norm: diffusers' vs model/fast_norm.py
    python -m bench.conv --repeats 10 --threads 2

`--kernel conv` compares PyTorch's own 3D convolutions with oneDNN's (model/onednn.py), with
diffusers' RMS norm; `--kernel norm` compares diffusers' RMS norm with the written-out one
(model/fast_norm.py), with oneDNN convolutions. Each repeat runs the same 4-step rollout (decode
included) once with each kernel, so both see the same state of a shared CPU; it prints the median
and every time, and the largest difference between the two kernels' predicted frames.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import positive_int
from bench.model import plans
from model.config import preset
from model.errors import ModelConfigError
from model.fast_norm import use_diffusers_rms_norm, use_fast_rms_norm
from model.onednn import onednn_available, use_native_conv3d, use_onednn_conv3d
from model.predictor import Predictor

# kernel -> (name of the old, name of the new, switch the modules to the new or back)
_KERNELS: dict[str, tuple[str, str, Callable[[torch.nn.Module, bool], int]]] = {
    "conv": ("native", "oneDNN",
             lambda m, new: (use_onednn_conv3d if new else use_native_conv3d)(m)),
    "norm": ("diffusers", "fast",
             lambda m, new: (use_fast_rms_norm if new else use_diffusers_rms_norm)(m)),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kernel", choices=sorted(_KERNELS), default="conv",
                        help="which two kernels to compare (default: conv)")
    parser.add_argument("--preset", default="sim-small")
    parser.add_argument("--repeats", type=positive_int, default=8, help="pairs of runs for K = 1")
    parser.add_argument("--repeats-many", type=positive_int, default=3, help="pairs of runs for K = 8")
    parser.add_argument("--threads", type=positive_int, default=1)
    args = parser.parse_args(argv)
    try:
        cfg = preset(args.preset)
    except ModelConfigError as exc:
        parser.error(f"--preset: {exc}")
    if not onednn_available():
        print("this PyTorch build has no oneDNN: nothing to compare")
        return 1
    torch.set_num_threads(args.threads)
    pr = Predictor.from_config(cfg, onednn=args.kernel == "norm", fast_norm=False)
    old, new, switch_module = _KERNELS[args.kernel]
    frame = np.random.default_rng(0).integers(0, 256, (*pr.image_size, 3), dtype=np.uint8)
    instruction = "pick up the red cube and place it in the bowl"

    def switch(to_new: bool) -> None:
        for m in (pr.vae, pr.transformer):
            switch_module(m, to_new)

    print(f"torch {torch.__version__}, {args.threads} threads, preset {args.preset}, 4-step "
          f"rollout of {cfg.max_frames} frames, decode included; {old} vs {new} {args.kernel}")
    for k, repeats in ((1, args.repeats), (8, args.repeats_many)):
        poses, grips = plans(cfg, k)
        times: dict[bool, list[float]] = {False: [], True: []}
        outputs: dict[bool, np.ndarray] = {}
        for to_new in (False, True):  # warm-up both
            switch(to_new)
            outputs[to_new] = pr.predict_many(frame, instruction, poses, grips)
        for _ in range(repeats):
            for to_new in (False, True):
                switch(to_new)
                t0 = time.perf_counter()
                pr.predict_many(frame, instruction, poses, grips)
                times[to_new].append(time.perf_counter() - t0)
        diff = int(np.abs(outputs[True].astype(np.int16) - outputs[False].astype(np.int16)).max())
        for to_new, name in ((False, old), (True, new)):
            t = times[to_new]
            print(f"K={k} {name:9s}: median {statistics.median(t) * 1e3:7.1f} ms  "
                  f"[{' '.join(f'{x * 1e3:.0f}' for x in t)}]")
        ratio = statistics.median(times[True]) / statistics.median(times[False])
        print(f"K={k}: {new} / {old} = {ratio:.2f}; largest pixel difference {diff} (uint8)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
