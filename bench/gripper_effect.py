"""How much does the gripper command change a prediction, next to a change of the arm's poses?

    python -m bench.gripper_effect --model dreamx_phi_ros/default_model \
        --candidates data/cands_heldout/transfer_cube_clean*/ [--start 16]

For each candidate set it predicts one window (the model's T frames) starting at true frame
``--start`` of each candidate's rollout (0: the set's observation), for the `nominal` plan as
recorded, with its grippers held open (g = 1) and held closed (g = 0), and for every other
candidate. It prints the PSNR (frames 1..T-1 of the window) of each prediction against the nominal
one, and next to it the same PSNR between the two simulated rollouts (`true`; none for the held
grippers, which were not simulated) and between the two rollouts encoded and decoded by the
model's autoencoder (`vae`: the largest difference its decoder shows, the floor under any
prediction): near 100 dB means the change did nothing. A model that follows the plan predicts
differences about as large as the autoencoded ones; a model whose gripper branch (eq. 4) is
silent scores the `grip` candidates far above them.
Candidates are tagged by what their plan changes in the window: `grip` (the gripper command only,
as `early_close` and `late_close` do), `pose`, or `same plan` (nothing differs in this window).
From a later start each candidate starts from its own true frame, so a difference there may come
from the start frame as well as from the plan.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from bench import add_model_arguments, positive_int, require_paths


def main(argv: list[str] | None = None) -> int:
    from dreamx_phi_ros.evaluation.candidates import read_candidate_set
    from dreamx_phi_ros.evaluation.metrics import fit_frames, psnr
    from dreamx_phi_ros.evaluation.models import load_model, vae_reconstruction

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(parser)
    parser.add_argument("--start", type=int, default=0,
                        help="the window's first frame in the candidates' rollouts (default 0)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=positive_int, default=1)
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="sampling steps (default: the checkpoint's sampler; e.g. 20 to look "
                             "at a teacher)")
    from dreamx_phi_ros.trained_on import camera_of

    args = parser.parse_args(argv)
    require_paths(parser, model=args.model, candidates=args.candidates)
    args.camera = camera_of(args.model, args.camera)
    if args.start < 0:
        parser.error(f"--start {args.start}: expected a frame index >= 0")
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    size = model.image_size
    s = args.start
    rows: dict[str, list[float]] = {}
    truths: dict[str, list[float]] = {}
    floors: dict[str, list[float]] = {}
    for bag in args.candidates:
        cs = read_candidate_set(bag, args.camera)
        if "nominal" not in cs.kinds:
            print(f"{cs.name}: no nominal candidate, skipped")
            continue
        length = cs.poses.shape[2]
        if s + 2 > length:
            print(f"{cs.name}: {length} frames, no window from frame {s}; skipped")
            continue
        n = min(model.max_frames, length - s)
        k0 = cs.kinds.index("nominal")
        poses, grips = cs.poses[:, :, s:s + n], cs.grippers[:, :, s:s + n]
        truth = fit_frames(cs.frames[:, s:s + n].reshape(-1, *cs.frames.shape[2:]), size)
        truth = truth.reshape(len(cs.kinds), n, *truth.shape[1:])
        others = [k for k in range(len(cs.kinds)) if k != k0]
        names = ["grippers held open", "grippers held closed"]
        plans = [(k0, grips[k0]), (k0, np.ones_like(grips[k0])), (k0, np.zeros_like(grips[k0]))]
        for k in others:
            moved = float(np.abs(poses[k] - poses[k0]).max()) > 1e-9
            gripped = float(np.abs(grips[k] - grips[k0]).max()) > 1e-9
            tag = "pose" if moved else "grip" if gripped else "same plan"
            names.append(f"{cs.kinds[k]} ({tag})")
            plans.append((k, grips[k]))
        # The start frame is the candidate's own true frame s (the set's observation for s = 0).
        first = fit_frames(cs.frame[None], size)[0] if s == 0 else None
        pred = [model.predict(first if first is not None else truth[k, 0], cs.instruction,
                              poses[k], g, seed=args.seed, steps=args.steps) for k, g in plans]
        scores = [float(psnr(p[1:], pred[0][1:]).mean()) for p in pred[1:]]
        true = [None, None, *(float(psnr(truth[k, 1:], truth[k0, 1:]).mean()) for k in others)]
        coded = {k: vae_reconstruction(model, truth[k]) for k in range(len(cs.kinds))}
        floor = [None, None,
                 *(float(psnr(coded[k][1:], coded[k0][1:]).mean()) for k in others)]
        print(f"{cs.name}: " + ", ".join(
            f"{a} {v:.1f}" + ("" if t is None else f" (true {t:.1f}, vae {f:.1f})")
            for a, v, t, f in zip(names, scores, true, floor, strict=True)), flush=True)
        for a, v, t, f in zip(names, scores, true, floor, strict=True):
            rows.setdefault(a, []).append(v)
            if t is not None and f is not None:
                truths.setdefault(a, []).append(t)
                floors.setdefault(a, []).append(f)
    print(f"\nPSNR (dB, frames {s + 1}..{s + model.max_frames - 1} or to the rollout's end) of each "
          "prediction against the "
          "nominal plan's, of the simulated rollouts (true) and of the rollouts autoencoded (vae), "
          "mean over sets")
    for a in sorted(rows):
        shown = (f"{np.mean(truths[a]):6.1f}  vae {np.mean(floors[a]):6.1f}" if a in truths
                 else "     -  vae      -")
        print(f"{a:32s} {np.mean(rows[a]):6.1f}  true {shown}  ({len(rows[a])} sets)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
