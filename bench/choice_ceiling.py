"""How well could any model ranked through this autoencoder choose plans? The VAE's ceiling.

    python -m bench.choice_ceiling --model dreamx_phi_ros/default_model \
        --candidates data/cands_heldout/*/ [--horizon 17]

For each candidate set it applies `dreamx-phi eval`'s plan-choice rule (the candidate whose frame
at the horizon is closest, PSNR, to the goal image: the true frame there of a successful
candidate) to two kinds of frames: each candidate's *true* frame (a perfect predictor) and the
same frame as the model's VAE draws it (the window of the model's length that ends there,
encoded and decoded; `dreamx_phi_ros.evaluation.models.autoencoded_ends`). A predicted frame comes out
of the same decoder, so where the VAE-drawn truth cannot rank a successful plan first, a
prediction is unlikely to: the figure is a practical ceiling on plan choice for a given
autoencoder, and needs no transformer training to measure (a VAE stage's folder will do). The
look-alike rows restrict the choice to the candidates whose true frame is within 30 dB of the
goal's (the ones only the object's fate tells apart). Per set it prints the look-alikes' scores
(dB against the goal, true / VAE-drawn) and which candidates each rule ranks first.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from bench import positive_int, require_paths


def main(argv: list[str] | None = None) -> int:
    from dreamx_phi_ros.evaluation.candidates import read_candidate_set, set_choice
    from dreamx_phi_ros.evaluation.config import EvalConfig
    from dreamx_phi_ros.evaluation.metrics import fit_frames
    from dreamx_phi_ros.evaluation.models import autoencoded_ends, load_model

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True,
                        help="model checkpoint folder (only its VAE is used)")
    parser.add_argument("--candidates", type=Path, nargs="+", required=True,
                        help="candidate-set bags of `dreamx-phi sim candidates`")
    parser.add_argument("--camera", default=None,
                        help="default: the camera the model was trained on (angle if none)")
    parser.add_argument("--horizon", type=int, default=None,
                        help="frames from the start, pose 0 included (default: each set's whole "
                             "recorded future, as `dreamx-phi eval --choice-horizon end`)")
    parser.add_argument("--threads", type=positive_int, default=1)
    from dreamx_phi_ros.trained_on import camera_of

    args = parser.parse_args(argv)
    require_paths(parser, model=args.model, candidates=args.candidates)
    args.camera = camera_of(args.model, args.camera)
    if args.horizon is not None and args.horizon < 2:
        parser.error(f"--horizon {args.horizon}: expected an int >= 2")
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    config = EvalConfig()
    totals: dict[str, list[float]] = {k: [] for k in (
        "random", "true", "vae", "lookalike random", "lookalike true", "lookalike vae")}
    for bag in args.candidates:
        cs = read_candidate_set(bag, args.camera)
        if not cs.success.any():
            print(f"{cs.name}: no successful candidate, skipped")
            continue
        h = min(args.horizon or cs.frames.shape[1], cs.frames.shape[1])
        true = np.stack([fit_frames(v[:h], model.image_size) for v in cs.frames])
        drawn = autoencoded_ends(model, true, h)
        exact = set_choice(cs, true[:, h - 1], true[:, h - 1], h, config)
        auto = set_choice(cs, drawn, true[:, h - 1], h, config)
        totals["random"].append(float(cs.success.mean()))
        totals["true"].append(exact["chosen_success"])
        totals["vae"].append(auto["chosen_success"])
        totals["lookalike random"].append(exact["lookalike_success"])
        totals["lookalike true"].append(exact["lookalike_chosen_success"])
        totals["lookalike vae"].append(auto["lookalike_chosen_success"])
        alike = [cs.kinds.index(k) for k in exact["lookalikes"]]
        scores = ", ".join(
            f"{cs.kinds[k]}{'*' if cs.success[k] else ''} {exact['scores'][k]:.1f}/"
            f"{auto['scores'][k]:.2f}" for k in alike)
        print(f"{cs.name} (frame {h - 1}, goal {exact['goal']}): look-alikes {scores}; "
              f"first: true {exact['chosen']}, VAE-drawn {auto['chosen']} "
              f"({'success' if auto['chosen_success'] == 1 else auto['chosen_success']})")
    if not totals["random"]:
        print("no candidate set with a successful candidate")
        return 1
    n = len(totals["random"])
    print(f"\n{n} sets (* = successful candidate; scores in dB against the goal, true / VAE-drawn)")
    for name in ("random", "true", "vae"):
        print(f"plan choice, {name:>6}: {100 * np.mean(totals[name]):5.1f} %"
              f"   among look-alikes: {100 * np.mean(totals['lookalike ' + name]):5.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
