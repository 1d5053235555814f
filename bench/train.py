"""Training throughput on this machine: optimizer steps per second and latent-cache throughput.

    python -m bench.train                       # tiny and sim-small
    python -m bench.train --presets tiny --steps 10 --batch-size 2

For each preset: the latent cache (clips encoded per second: VAE of frames and depth, text,
teacher tokens of the V-JEPA stand-in), teacher steps per second and distillation generator steps
per second (each with its fake-score updates), on synthetic clips of the preset's size. Steps are
timed after one warm-up step; the cache is timed on its first (cold) build.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import torch

from bench import positive_int
from model.config import preset
from model.data import SyntheticClips
from model.errors import ModelConfigError
from model.trainer import recipe, train


def _quiet(_: str) -> None:
    pass


def bench(name: str, steps: int, batch: int, clips: int, root: Path) -> None:
    mc = preset(name)
    source = SyntheticClips(clips, frames=mc.max_frames, height=mc.height, width=mc.width)
    common = dict(batch_size=batch, held_out_episodes=0, eval_clips=0, log_every=1)
    # Cold cache build, timed alone (one teacher step on top of it, subtracted below).
    t0 = time.perf_counter()
    first = train(recipe("teacher", name, steps=1, **common), source, root / "t",
                  show_progress=False, log=_quiet)
    cold = time.perf_counter() - t0
    shutil.copytree(root / "t" / "cache", root / "t-warm" / "cache")  # a new run, the same cache
    t0 = time.perf_counter()
    warm = train(recipe("teacher", name, steps=1, **common), source, root / "t-warm",
                 show_progress=False, log=_quiet)
    warm_s = time.perf_counter() - t0
    if not warm.cache_hit or first.cache_hit:
        raise RuntimeError("latent cache was not reused as expected")
    print(f"{name}: latent cache {clips} clips of {mc.max_frames} frames at "
          f"{mc.height}x{mc.width}: {clips / max(1e-9, cold - warm_s):.2f} clips/s "
          f"({(cold - warm_s) / clips * 1000:.0f} ms/clip)")
    for stage in ("teacher", "distill"):
        init = root / "t" / "model" if stage == "distill" else None
        out = root / f"{stage}-run"
        cfg = recipe(stage, name, steps=steps + 1, checkpoint_every=10**9, **common)
        result = train(cfg, source, out, init=init, show_progress=False, log=_quiet)
        per_step = _step_times(out)
        timed = per_step[1:] if len(per_step) > 1 else per_step
        rate = len(timed) / max(1e-9, sum(timed))
        extra = (f", {cfg.distill.fake_updates_per_generator} fake-score updates per step"
                 if stage == "distill" else "")
        print(f"{name}: {stage} {rate:.2f} steps/s (batch {batch}{extra}; "
              f"final loss {result.losses[-1]:.4g})")


def _step_times(out: Path) -> list[float]:
    import json

    lines = (out / "log.jsonl").read_text(encoding="utf-8").splitlines()
    return [json.loads(line)["step_s"] for line in lines if "step_s" in json.loads(line)]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "sim-small"])
    parser.add_argument("--steps", type=positive_int, default=5)
    parser.add_argument("--batch-size", type=positive_int, default=2)
    parser.add_argument("--clips", type=positive_int, default=4)
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch threads (1 is fastest for these sizes on a shared CPU)")
    args = parser.parse_args(argv)
    for name in args.presets:  # before any run, not after the presets before it
        try:
            preset(name)
        except ModelConfigError as exc:
            parser.error(f"--presets: {exc}")
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.presets:
            bench(name, args.steps, args.batch_size, args.clips, Path(tmp) / name)


if __name__ == "__main__":
    main()
