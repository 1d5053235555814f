"""How far a prediction moves toward a perturbed plan's true future, per candidate set.

    python -m bench.plan_following --model dreamx_phi_ros/default_model \
        --candidates data/cands_heldout/*/ --kind grasp_offset --against nominal

For each candidate set, d_true = true(kind) - true(against) and d_pred = pred(kind) -
pred(against) over frames 1..T-1 of one window (pixels, 0-255). It prints the mean absolute size
of both, their correlation (does the prediction move the right way?) and the gain
<d_pred, d_true> / <d_true, d_true> (how much of the way: 1 = the whole true difference, 0 = the
prediction ignores the perturbation). Action faithfulness (``dreamx-phi eval``) needs the
prediction past the half-way point, so a positive correlation with a gain well under 0.5 is a
model that hears the plan but under-moves.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from bench import positive_int, require_paths


def main(argv: list[str] | None = None) -> int:
    from dreamx_phi_ros.evaluation.candidates import read_candidate_set
    from dreamx_phi_ros.evaluation.metrics import fit_frames
    from dreamx_phi_ros.evaluation.models import load_model

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="model checkpoint folder")
    parser.add_argument("--candidates", type=Path, nargs="+", required=True,
                        help="candidate-set bags of `dreamx-phi sim candidates`")
    parser.add_argument("--kind", default="grasp_offset")
    parser.add_argument("--against", default="nominal")
    parser.add_argument("--camera", default=None,
                        help="default: the camera the model was trained on (angle if none)")
    parser.add_argument("--threads", type=positive_int, default=1)
    from dreamx_phi_ros.trained_on import camera_of

    args = parser.parse_args(argv)
    require_paths(parser, model=args.model, candidates=args.candidates)
    args.camera = camera_of(args.model, args.camera)
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    T, size = model.max_frames, model.image_size
    rows = []
    print(f"{'set':45s} {'|d_true|':>8s} {'|d_pred|':>8s} {'corr':>6s} {'gain':>6s}")
    for bag in args.candidates:
        cs = read_candidate_set(bag, args.camera)
        if args.kind not in cs.kinds or args.against not in cs.kinds:
            print(f"{cs.name:45s} (no {args.kind} or {args.against})")
            continue
        pick = [cs.kinds.index(args.kind), cs.kinds.index(args.against)]
        n = min(T, cs.poses.shape[2], cs.frames.shape[1])
        true = np.stack([fit_frames(cs.frames[k][:n], size) for k in pick]).astype(np.float64)
        pred = model.predict_many(fit_frames(cs.frame[None], size)[0], cs.instruction,
                                  cs.poses[pick][:, :, :n], cs.grippers[pick][:, :, :n]
                                  ).astype(np.float64)
        d_true = (true[0] - true[1])[1:].ravel()
        d_pred = (pred[0] - pred[1])[1:].ravel()
        corr = float(d_true @ d_pred / (np.linalg.norm(d_true) * np.linalg.norm(d_pred) + 1e-12))
        gain = float(d_true @ d_pred / (d_true @ d_true + 1e-12))
        rows.append((np.abs(d_true).mean(), np.abs(d_pred).mean(), corr, gain))
        print(f"{cs.name:45s} {rows[-1][0]:8.2f} {rows[-1][1]:8.2f} {corr:+6.2f} {gain:+6.2f}")
    if rows:
        mean = np.mean(rows, axis=0)
        print(f"{'mean over ' + str(len(rows)) + ' sets':45s} {mean[0]:8.2f} {mean[1]:8.2f} "
              f"{mean[2]:+6.2f} {mean[3]:+6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
