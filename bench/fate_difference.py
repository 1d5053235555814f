"""Does the prediction draw what tells a goal's look-alikes apart? Truth, autoencoder and model.

    python -m bench.fate_difference --model dreamx_phi_ros/default_model \
        --candidates data/cands_heldout/*/ [--frames 16 32 48] [--threads 1]

In a candidate set the goal's *look-alikes* (`dreamx-phi eval`: the candidates whose true end
frame is within 30 dB of the goal's) end with the arms where the goal has them; what differs is
the object's fate, over 1 % of the frame or less. For each look-alike k and the goal candidate g,
at the frames asked and at the set's end, the bench takes the *fate region*: the pixels where
their true frames differ by more than ``--threshold`` grey levels (summed over RGB). Over that
region it prints the mean absolute difference between k and g (summed over RGB) of three
renderings of their futures: the simulator's (`true`), the true rollouts encoded and decoded by
the model's VAE (`vae`: what its decoder can show) and the model's predictions, windows chained
from the set's observation as `dreamx-phi eval` does (`pred`). Outside the region the same
figure for `vae` and `pred` says how much of a difference is noise. A model whose predictions
follow the object's fate shows `pred` near `vae` inside the region; the plan-choice rule can
rank a successful look-alike first only from such a difference.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from numpy.typing import NDArray

from bench import add_model_arguments, positive_int, require_paths


def fate_region(a: NDArray[np.uint8], b: NDArray[np.uint8], threshold: float) -> NDArray[np.bool_]:
    """Pixels (H, W) where two frames (H, W, 3) differ by more than ``threshold`` (RGB summed)."""
    return np.abs(a.astype(np.float64) - b).sum(-1) > threshold


def region_difference(a: NDArray[np.uint8], b: NDArray[np.uint8],
                      region: NDArray[np.bool_]) -> tuple[float, float]:
    """Mean absolute difference (RGB summed) of two frames inside and outside ``region``."""
    d = np.abs(a.astype(np.float64) - b).sum(-1)
    return float(d[region].mean()), float(d[~region].mean()) if (~region).any() else 0.0


def add_region_arguments(parser: argparse.ArgumentParser, counted: str) -> None:
    """The fate region's options (``--threshold``, ``--min-pixels``) and the sampling ones
    (``--seed``, ``--threads``, ``--steps``), shared by this bench and `bench.fate_fit`;
    ``counted`` names what a too-small region leaves out ("a frame", "a pair")."""
    parser.add_argument("--threshold", type=float, default=60.0,
                        help="grey levels, RGB summed, that put a pixel in the fate region")
    parser.add_argument("--min-pixels", type=int, default=10,
                        help=f"{counted} whose fate region is smaller is not counted")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=positive_int, default=1)
    parser.add_argument("--steps", type=int, default=None,
                        help="sampling steps (default: the checkpoint's sampler; e.g. 10 to look "
                             "at a teacher)")


def main(argv: list[str] | None = None) -> int:
    from dreamx_phi_ros.evaluation.candidates import read_candidate_set, set_choice
    from dreamx_phi_ros.evaluation.config import EvalConfig
    from dreamx_phi_ros.evaluation.metrics import fit_frames
    from dreamx_phi_ros.evaluation.models import load_model, vae_reconstruction
    from dreamx_phi_ros.predictor.chain import predict_chained

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(parser)
    parser.add_argument("--frames", type=int, nargs="*", default=[16, 32, 48],
                        help="frames to measure besides each set's last (default 16 32 48: the "
                             "ends of the chained windows)")
    add_region_arguments(parser, "a frame")
    from dreamx_phi_ros.trained_on import camera_of

    args = parser.parse_args(argv)
    require_paths(parser, model=args.model, candidates=args.candidates)
    args.camera = camera_of(args.model, args.camera)
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps {args.steps}: expected an int >= 1")
    if any(f < 1 for f in args.frames):
        parser.error(f"--frames {args.frames}: expected frame indices >= 1")
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    config = EvalConfig()
    rows: list[tuple[str, str, str, int, float, float, float, float, float]] = []
    for bag in args.candidates:
        cs = read_candidate_set(bag, args.camera)
        if not cs.success.any():
            print(f"{cs.name}: no successful candidate, skipped")
            continue
        h = cs.frames.shape[1]
        true = np.stack([fit_frames(v, model.image_size) for v in cs.frames])
        choice = set_choice(cs, true[:, -1], true[:, -1], h, config)
        g = cs.kinds.index(choice["goal"])
        alike = [cs.kinds.index(k) for k in choice["lookalikes"] if cs.kinds.index(k) != g]
        if not alike:
            continue
        pred = predict_chained(model, fit_frames(cs.frame[None], model.image_size)[0], cs.instruction,
                               cs.poses[:, :, :h], cs.grippers[:, :, :h], seed=args.seed,
                               steps=args.steps)
        drawn = {k: vae_reconstruction(model, true[k]) for k in [g, *alike]}
        for k in alike:
            for f in sorted({*(f for f in args.frames if f < h), h - 1}):
                region = fate_region(true[k, f], true[g, f], args.threshold)
                if region.sum() < args.min_pixels:
                    continue
                t_in, _ = region_difference(true[k, f], true[g, f], region)
                v_in, v_out = region_difference(drawn[k][f], drawn[g][f], region)
                p_in, p_out = region_difference(pred[k, f], pred[g, f], region)
                at = "end" if f == h - 1 else str(f)
                rows.append((cs.name, cs.kinds[k], at, int(region.sum()), t_in, v_in, v_out,
                             p_in, p_out))
        print(f"{cs.name}: goal {cs.kinds[g]}, look-alikes {[cs.kinds[k] for k in alike]}",
              flush=True)
    if not rows:
        print("no look-alike with a fate region")
        return 1
    print("\nmean |difference| from the goal candidate, grey levels summed over RGB "
          "(inside the fate region / outside it)")
    print(f"{'frame':>6} {'kind':>13} {'pairs':>5} {'region px':>9} {'true':>6} "
          f"{'vae':>13} {'pred':>13} {'pred / vae':>10}")
    order = [str(f) for f in sorted(set(args.frames))] + ["end"]
    kinds = sorted({r[1] for r in rows})
    for at in order:
        for kind in ["all", *kinds]:
            sel = [r for r in rows if r[2] == at and kind in ("all", r[1])]
            if not sel:
                continue
            m = np.mean([r[3:] for r in sel], axis=0)
            print(f"{at:>6} {kind:>13} {len(sel):>5} {m[0]:>9.0f} {m[1]:>6.1f} "
                  f"{m[2]:>6.1f} / {m[3]:<4.1f} {m[4]:>6.1f} / {m[5]:<4.1f} {m[4] / m[2]:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
