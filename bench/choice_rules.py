"""Which rule should rank the model's predictions against the goal? Plan choice under several rules.

    python -m bench.choice_rules --model dreamx_phi_ros/default_model \
        --candidates data/cands_dev/*/ [--seeds 0 100 200] [--tail 5] [--threads 2]

`dreamx-phi eval` ranks the candidates of a set by one number: the PSNR between the frame the
model predicts at the set's end (windows chained, `dreamx_phi_ros.predictor.chain`) and the goal
image (the true end frame of a successful candidate). This bench predicts every set once per
noise seed and applies, to the same frames, the rules below (higher ranks first):

- `psnr_end`: the evaluation's rule; with the first seed 0 it reproduces `dreamx-phi eval`;
- `ssim_end`: SSIM instead of PSNR (structure, less weight on a uniform shift of grey);
- `psnr_tail`: the mean PSNR of the last `--tail` predicted frames against the goal (the scene
  is at rest by the end, so the frames are near repeats and their errors partly independent);
- `latent_end`: minus the mean squared difference of the model's own VAE latents of the
  predicted end frame and of the goal, each encoded as an image (the space the model is
  trained in, before the decoder);
- `psnr_change`: the PSNR over the pixels where the goal differs from the observation (more
  than 60 grey levels, RGB summed, grown by 2 pixels): where the task changes the scene, the
  arms' and the object's start and goal places, without the static background's errors;
- `psnr_end_mean`: `psnr_end` averaged over the seeds (an expected score under the model's
  noise, as a planner sampling several futures would use);
- `psnr_meanimage`: the PSNR of the seeds' mean end frame.

Rules are meant to be chosen on sets the held-out figures never see (a `--seed` range of
`dreamx-phi sim candidates` other than the held-out sets'), then read once on the held-out
sets. Per set it prints each rule's first choice; then each rule's success against random
choice, over all sets and among the goal's look-alikes (true end frame within 30 dB of the
goal: the candidates only the object's fate tells apart).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from bench import add_model_arguments, positive_int, require_paths

RULES = ("psnr_end", "ssim_end", "psnr_tail", "latent_end", "psnr_change", "psnr_end_mean",
         "psnr_meanimage")
CHANGE_THRESHOLD = 60.0
"""Grey levels, RGB summed: a pixel of the goal this far from the observation has changed."""


def image_latents(model: Any, frames: NDArray[np.uint8]) -> NDArray[np.float64]:
    """(K, H, W, 3) uint8 -> (K, C * h * w) float64: each frame encoded alone by the model's VAE,
    normalised as the transformer's inputs are."""
    from model.vae import frames_to_video

    with torch.no_grad():
        x = frames_to_video(frames[:, None], device=model.device, dtype=model.dtype)
        z = model.vae.encode(x)
    return z.float().reshape(z.shape[0], -1).cpu().numpy().astype(np.float64)


def change_region(observation: NDArray[np.uint8], goal: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """Pixels (H, W) where ``goal`` differs from ``observation`` by more than
    :data:`CHANGE_THRESHOLD`, grown by 2 pixels; every pixel where none differs."""
    import cv2

    changed = np.abs(goal.astype(np.float64) - observation).sum(-1) > CHANGE_THRESHOLD
    if not changed.any():
        return np.ones(changed.shape, bool)
    grown = cv2.dilate(changed.astype(np.uint8), np.ones((5, 5), np.uint8))
    return np.asarray(grown, bool)


def region_psnr(pred: NDArray[np.uint8], goal: NDArray[np.uint8],
                region: NDArray[np.bool_]) -> float:
    """PSNR (dB, peak 255, capped at 100) of two frames (H, W, 3) over ``region``'s pixels
    (the evaluation's object PSNR on an already grown region)."""
    from dreamx_phi_ros.evaluation.metrics import object_psnr

    value = object_psnr(pred[None], goal[None], region[None], margin=0)
    if value is None:
        raise ValueError("region_psnr: the region is empty")
    return value


def rule_scores(pred: dict[int, NDArray[np.uint8]], goal: NDArray[np.uint8],
                observation: NDArray[np.uint8], tail: int,
                latents: Callable[[NDArray[np.uint8]], NDArray[np.float64]]
                ) -> dict[str, list[float]]:
    """Per rule, one score per candidate (higher ranks first). ``pred``: seed -> (K, T, H, W, 3)
    chained predictions whose last frame is at the goal's time, the first seed's for the
    single-seed rules; ``goal``, ``observation``
    (the frame the predictions start from): (H, W, 3)."""
    from dreamx_phi_ros.evaluation.metrics import psnr, ssim

    seeds = list(pred)  # the first given seed's predictions give the single-seed rules
    first = pred[seeds[0]]
    K = first.shape[0]
    g1 = goal[None]
    ends = {s: pred[s][:, -1] for s in seeds}
    z_goal = latents(g1)[0]
    z_end = latents(ends[seeds[0]])
    region = change_region(observation, goal)
    stacked = np.stack([ends[s].astype(np.float64) for s in seeds])
    mean_image: NDArray[np.uint8] = np.clip(np.round(stacked.mean(axis=0)), 0, 255).astype(np.uint8)
    return {
        "psnr_end": [float(psnr(ends[seeds[0]][k:k + 1], g1)[0]) for k in range(K)],
        "ssim_end": [float(ssim(ends[seeds[0]][k:k + 1], g1)[0]) for k in range(K)],
        "psnr_tail": [float(psnr(first[k, -tail:], np.repeat(g1, tail, axis=0)).mean())
                      for k in range(K)],
        "latent_end": [-float(np.mean((z_end[k] - z_goal) ** 2)) for k in range(K)],
        "psnr_change": [region_psnr(ends[seeds[0]][k], goal, region) for k in range(K)],
        "psnr_end_mean": [float(np.mean([psnr(ends[s][k:k + 1], g1)[0] for s in seeds]))
                          for k in range(K)],
        "psnr_meanimage": [float(psnr(mean_image[k:k + 1], g1)[0]) for k in range(K)],
    }


def main(argv: list[str] | None = None) -> int:
    from dreamx_phi_ros.evaluation.candidates import choose, read_candidate_set, set_choice
    from dreamx_phi_ros.evaluation.config import EvalConfig
    from dreamx_phi_ros.evaluation.metrics import fit_frames
    from dreamx_phi_ros.evaluation.models import load_model
    from dreamx_phi_ros.predictor.chain import predict_chained
    from dreamx_phi_ros.trained_on import camera_of

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(parser)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 100, 200],
                        help="noise seeds (window w of a chain uses seed + w); the first one's "
                             "predictions give every single-seed rule")
    parser.add_argument("--tail", type=int, default=5, help="frames of `psnr_tail`")
    parser.add_argument("--threads", type=positive_int, default=1)
    args = parser.parse_args(argv)
    require_paths(parser, model=args.model, candidates=args.candidates)
    if args.tail < 1:
        parser.error(f"--tail {args.tail}: expected an int >= 1")
    if any(s < 0 for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds {args.seeds}: expected distinct ints >= 0")
    args.camera = camera_of(args.model, args.camera)
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    config = EvalConfig()
    size = model.image_size
    success: dict[str, list[float]] = {r: [] for r in ("random", *RULES)}
    alike_success: dict[str, list[float]] = {r: [] for r in ("random", *RULES)}
    start = time.perf_counter()
    for bag in args.candidates:
        cs = read_candidate_set(bag, args.camera)
        if not cs.success.any():
            print(f"{cs.name}: no successful candidate, skipped")
            continue
        h = min(cs.poses.shape[2], cs.frames.shape[1])
        frame = fit_frames(cs.frame[None], size)[0]
        pred = {s: predict_chained(model, frame, cs.instruction, cs.poses[:, :, :h],
                                   cs.grippers[:, :, :h], seed=s) for s in args.seeds}
        true_end = np.stack([fit_frames(v[h - 1:h], size)[0] for v in cs.frames])
        # the evaluation's goal and look-alikes (its choice itself is the psnr_end rule)
        base = set_choice(cs, pred[args.seeds[0]][:, -1], true_end, h, config)
        goal_idx = cs.kinds.index(base["goal"])
        goal = true_end[goal_idx]
        alike = [cs.kinds.index(k) for k in base["lookalikes"]]
        scores = rule_scores(pred, goal, frame, args.tail, lambda f: image_latents(model, f))
        success["random"].append(float(cs.success.mean()))
        alike_success["random"].append(float(cs.success[alike].mean()))
        firsts = []
        for rule in RULES:
            top, ok = choose(scores[rule], cs.success)
            success[rule].append(ok)
            _, ok_alike = choose([scores[rule][k] for k in alike], cs.success[alike])
            alike_success[rule].append(ok_alike)
            firsts.append(f"{rule} {'/'.join(cs.kinds[k] for k in top)}"
                          f"{'*' if ok == 1 else ''}")
        print(f"{cs.name} (frame {h - 1}, goal {cs.kinds[goal_idx]}, look-alikes "
              f"{len(alike)}): " + ", ".join(firsts), flush=True)
    if not success["random"]:
        print("no candidate set with a successful candidate")
        return 1
    n = len(success["random"])
    rand = float(np.mean(success["random"]))
    print(f"\n{n} sets, seeds {args.seeds}, {time.perf_counter() - start:.0f} s "
          "(* = the first choice succeeds)")
    for rule in ("random", *RULES):
        rate = float(np.mean(success[rule]))
        print(f"{rule:>15}: {100 * rate:5.1f} % ({rate / rand:.2f}x random)   among look-alikes "
              f"{100 * float(np.mean(alike_success[rule])):5.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
