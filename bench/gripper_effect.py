"""How much does the gripper command change a prediction, next to a change of the arm's poses?

    python -m bench.gripper_effect --model dreamx_phi_ros/default_model \
        --candidates data/cands_heldout/transfer_cube_clean*/

For each candidate set it predicts one window (the model's T frames) from the set's observation for
the `nominal` plan as recorded, with its grippers held open (g = 1) and held closed (g = 0), and
for every other candidate. It prints the PSNR (frames 1..T) of each prediction against the nominal
one: near 100 dB means the change did nothing. Candidates are tagged by what their plan changes in
the window: `grip` (the gripper command only, as `early_close` and `late_close` do), `pose`, or
`same plan` (nothing differs yet in this window). A model whose gripper branch (eq. 4) is silent
scores `grip` candidates and the held-open and held-closed grippers far above the `pose` ones,
although the simulator's futures for them differ (a grasp that closes early misses the object).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    from dreamx_phi_ros.evaluation import _fit, _load, psnr, read_candidate_set

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="model checkpoint folder")
    parser.add_argument("--candidates", type=Path, nargs="+", required=True,
                        help="candidate-set bags of `dreamx-phi sim candidates`")
    parser.add_argument("--camera", default="angle")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=None,
                        help="sampling steps (default: the checkpoint's sampler; e.g. 20 to look "
                             "at a teacher)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = _load(args.model)
    size = model.image_size
    rows: dict[str, list[float]] = {}
    for bag in args.candidates:
        cs = read_candidate_set(bag, args.camera)
        if "nominal" not in cs.kinds:
            print(f"{cs.name}: no nominal candidate, skipped")
            continue
        n = min(model.max_frames, cs.poses.shape[2])
        k0 = cs.kinds.index("nominal")
        poses, grips = cs.poses[:, :, :n], cs.grippers[:, :, :n]
        others = [k for k in range(len(cs.kinds)) if k != k0]
        plan_p = np.stack([poses[k0], poses[k0], poses[k0], *(poses[k] for k in others)])
        plan_g = np.stack([grips[k0], np.ones_like(grips[k0]), np.zeros_like(grips[k0]),
                           *(grips[k] for k in others)])
        pred = model.predict_many(_fit(cs.frame[None], size)[0], cs.instruction, plan_p, plan_g,
                                  seed=args.seed, steps=args.steps)
        names = ["grippers held open", "grippers held closed"]
        for k in others:
            moved = float(np.abs(poses[k] - poses[k0]).max()) > 1e-9
            gripped = float(np.abs(grips[k] - grips[k0]).max()) > 1e-9
            tag = "pose" if moved else "grip" if gripped else "same plan"
            names.append(f"{cs.kinds[k]} ({tag})")
        scores = [float(psnr(pred[r + 1, 1:], pred[0, 1:]).mean()) for r in range(len(names))]
        print(f"{cs.name}: " + ", ".join(f"{a} {s:.1f}" for a, s in zip(names, scores, strict=True)),
              flush=True)
        for a, s in zip(names, scores, strict=True):
            rows.setdefault(a, []).append(s)
    print(f"\nPSNR (dB, frames 1..{model.max_frames - 1}) of each prediction against the nominal "
          "plan's, mean over sets")
    for a in sorted(rows):
        print(f"{a:32s} {np.mean(rows[a]):6.1f}  ({len(rows[a])} sets)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
