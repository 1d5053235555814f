"""FSDP against DDP on this machine: `torchrun --nproc_per_node 2` (gloo), tiny teacher, 4 steps.

    python -m bench.train_fsdp

Runs `test/train/fsdp_driver.py` (a DDP run, an FSDP run, an FSDP run interrupted after step 2
and resumed, and the DDP step-2 checkpoint resumed under FSDP) and prints, for the step-4
weights, EMA, optimizer moments and the exported model, the largest absolute difference between
the runs, and the per-step losses.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from safetensors.torch import load_file

FILES = ("checkpoints/step-0000004/weights.safetensors", "checkpoints/step-0000004/ema.safetensors",
         "checkpoints/step-0000004/optim.safetensors", "model/transformer.safetensors")


def _max_diff(a: Path, b: Path) -> tuple[int, float, bool]:
    x, y = load_file(str(a)), load_file(str(b))
    if x.keys() != y.keys():
        raise SystemExit(f"{a} and {b} hold different tensors")
    diffs = [float((x[k].double() - y[k].double()).abs().max()) for k in x if x[k].numel()]
    return len(x), max(diffs), all(x[k].equal(y[k]) for k in x)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.parse_args(argv)  # no options; --help says what it runs instead of running it
    root = Path(__file__).resolve().parents[1]
    torchrun = Path(sys.executable).with_name("torchrun")
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
        proc = subprocess.run(
            [str(torchrun), "--nproc_per_node", "2", "--master_port", str(29600 + os.getpid() % 300),
             str(root / "test" / "train" / "fsdp_driver.py"), tmp],
            env=env, cwd=root, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            print(proc.stderr[-3000:], file=sys.stderr)
            return proc.returncode
        out = Path(tmp)
        losses = json.loads((out / "losses.json").read_text(encoding="utf-8"))
        for name, values in losses.items():
            print(f"losses {name:6s}: " + " ".join(f"{v:.7f}" for v in values))
        for a, b in (("ddp", "fsdp"), ("fsdp", "resume"), ("ddp", "cross")):
            for file in FILES:
                n, diff, equal = _max_diff(out / a / file, out / b / file)
                print(f"{a:4s} vs {b:6s} {file:44s} {n:4d} tensors  max |diff| {diff:.3g}"
                      f"{'  (bitwise equal)' if equal else ''}")
        n, moved, _ = _max_diff(out / "fsdp" / "checkpoints/step-0000002/weights.safetensors",
                                out / "fsdp" / FILES[0])
        print(f"for scale: fsdp weights step 2 -> 4 change by max |diff| {moved:.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
