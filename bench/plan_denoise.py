"""At which noise level does a model lose what a plan changes? Its clean estimates, pair by pair.

    python -m bench.plan_denoise --model runs/teacherL_model --dataset data/ds_pairs \
        [--every 8] [--start-range 8 40] [--kinds early_close late_close] [--threads 2]

On `--every-kind` data (as `bench.fate_fit`), each clip of a kind in ``--kinds`` and the
`scripted` clip of its start are encoded by the model's autoencoder (latents x_a, x_b) and noised
with one noise to each sigma of the teacher's sampling grid (``--sigma-steps`` Euler steps of the
checkpoint's shift), the observation latent kept clean as in sampling. The network's clean
estimate x0 = x_sigma - sigma v (v its velocity, `model.sampler`) is taken three times: from each clip's own
noisy latents under its own plan, and from the scripted clip's noisy latents under the other
plan. Over the latent tokens of the fate region (the pixels where the two clips' true last
frames differ, as in `bench.fate_difference`, pooled to the latent grid) of the last latent
frame, the bench prints how far each estimated difference goes along the true one,
<d_hat, d> / |d|^2 with d = x_b - x_a:

- `own`: both estimates from their own noisy latents, as training sees them. At low sigma the
  noisy latents already hold most of d, so a model that ignores the plan still scores near 1.
- `plan`: the same noisy latents, the scripted clip's, under the two plans: what the plan alone
  moves. That is what decides a sample at high sigma, where the noisy latents hold nothing of d
  yet: 1 means the plan moves the estimate all the way to the other clip's latents, 0 not at all.

No sampling and no decoding: it measures the network in the space its loss is computed in.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from bench import positive_int, require_paths


def latent_region(region: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A pixel region (H, W) as the latent tokens (h, w) that hold any of its pixels."""
    h, w = size
    H, W = region.shape
    if H % h or W % w:
        raise ValueError(f"region {region.shape} does not tile into a latent grid of {size}")
    return np.asarray(region.reshape(h, H // h, w, W // w).any(axis=(1, 3)))


def along(estimate: torch.Tensor, truth: torch.Tensor) -> float:
    """<estimate, truth> / |truth|^2: how far ``estimate`` goes along ``truth`` (1 = all of it)."""
    norm = float(truth.pow(2).sum())
    return float((estimate * truth).sum()) / norm if norm > 0 else float("nan")


def main(argv: list[str] | None = None) -> int:
    from bench.fate_difference import fate_region
    from bench.fate_fit import paired_starts
    from dreamx_phi_ros.evaluation.models import load_model
    from dreamx_phi_ros.lerobot.errors import DatasetError
    from dreamx_phi_ros.train import LeRobotClips, TrainCommandError
    from model.sampler import add_noise, clean_from_velocity, teacher_sigmas
    from model.transformer import ti2v_timesteps
    from model.vae import frames_to_video

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="model checkpoint folder")
    parser.add_argument("--dataset", type=Path, required=True,
                        help="LeRobot dataset converted from `dreamx-phi dataset --every-kind` bags")
    parser.add_argument("--camera", default=None,
                        help="default: the camera the model was trained on (angle if none)")
    parser.add_argument("--every", type=int, default=8,
                        help="clip starts every N frames of each episode (default 8)")
    parser.add_argument("--start-range", type=int, nargs=2, default=None,
                        metavar=("FIRST", "LAST"),
                        help="only clips whose first frame is from FIRST to LAST (default: all)")
    parser.add_argument("--plan-poses", choices=("action", "state"), default=None,
                        help="the plans' TCP poses, as the model was trained (`--plan-poses` of "
                             "train-subset): measured (default) or commanded")
    parser.add_argument("--kinds", nargs="+", default=["early_close", "late_close"],
                        help="kinds compared with the scripted clip of their start")
    parser.add_argument("--sigma-steps", type=int, default=10,
                        help="the sigmas of this many teacher Euler steps (default 10)")
    parser.add_argument("--threshold", type=float, default=60.0,
                        help="grey levels, RGB summed, that put a pixel in the fate region")
    parser.add_argument("--min-pixels", type=int, default=10,
                        help="a pair whose fate region is smaller is not counted")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=positive_int, default=1)
    from dreamx_phi_ros.trained_on import camera_of, plan_poses_of

    args = parser.parse_args(argv)
    require_paths(parser, model=args.model, dataset=args.dataset)
    args.camera = camera_of(args.model, args.camera)
    args.plan_poses = plan_poses_of(args.model, args.plan_poses)
    if args.every < 1:
        parser.error(f"--every {args.every}: expected an int >= 1")
    if args.sigma_steps < 1:
        parser.error(f"--sigma-steps {args.sigma_steps}: expected an int >= 1")
    first, last = args.start_range if args.start_range is not None else (0, None)
    if last is not None and not 0 <= first <= last:
        parser.error(f"--start-range {first} {last}: expected 0 <= FIRST <= LAST")
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    try:
        clips = LeRobotClips(args.dataset, frames=model.max_frames - 1, stride=1,
                             cameras=[args.camera], size=model.image_size,
                             plan_poses=args.plan_poses)
        sources = clips.clip_sources()
    except (TrainCommandError, DatasetError) as exc:
        parser.error(str(exc))
    sc = model.config.sampler
    sigmas = [float(s) for s in teacher_sigmas(args.sigma_steps, sc.teacher_shift)[:-1]]
    tokens = model.config.tokens_per_frame()

    @torch.no_grad()
    def encoded(frames: np.ndarray) -> torch.Tensor:
        x = frames_to_video(frames, device=model.device, dtype=model.dtype)[None]
        return model.vae.encode(x)

    rows: dict[tuple[str, str, int], list[tuple[list[float], list[float]]]] = {}
    for key, kinds in paired_starts(sources, args.every, (first, last), args.kinds).items():
        ref = clips[kinds["scripted"]]
        xa = encoded(ref.frames)
        text = model.encode_text(ref.instruction)
        for kind in (k for k in args.kinds if k in kinds):
            other = clips[kinds[kind]]
            region = fate_region(other.frames[-1], ref.frames[-1], args.threshold)
            if region.sum() < args.min_pixels:
                continue
            tok = torch.from_numpy(latent_region(region, model.config.latent_size))
            xb = encoded(other.frames)
            d = (xb - xa)[0, :, -1][:, tok]
            # rows: the scripted clip under its plan, the other clip under its plan, the scripted
            # clip's noisy latents under the other plan
            poses = np.stack([ref.poses, other.poses, other.poses])
            grips = np.stack([ref.grippers, other.grippers, other.grippers])
            actions = model.actions_for(poses, grips)
            noise = torch.randn(xa.shape, generator=torch.Generator().manual_seed(args.seed))
            own, plan = [], []
            for sigma in sigmas:
                s = torch.full((3,), sigma)
                x0 = torch.cat([xa, xb, xa])
                xs = add_noise(x0, noise.expand_as(x0), s)
                xs[:, :, :1] = x0[:, :, :1]
                ts = ti2v_timesteps(s * sc.num_train_timesteps, xs.shape[2], tokens)
                with torch.no_grad():
                    v = model.transformer(xs, ts, text.expand(3, -1, -1), actions).sample
                est = clean_from_velocity(xs, v, s)[:, :, -1][:, :, tok]
                own.append(along(est[1] - est[0], d))
                plan.append(along(est[2] - est[0], d))
            task = key.split("_seed")[0].rsplit("_", 1)[0]  # <task>_<variant>_seed<N>, start_key
            start = int(key.rsplit("@", 1)[1])
            rows.setdefault((task, kind, start), []).append((own, plan))
            print(f"{key} {kind}: region {int(region.sum())} px ({int(tok.sum())} tokens), plan "
                  + " ".join(f"{p:+.2f}" for p in plan), flush=True)
    if not rows:
        parser.error(f"{args.dataset}: no start with a scripted clip and one of {args.kinds} "
                     f"whose last frames differ in {args.min_pixels} pixels or more")
    print(f"\n<d_hat, d> / |d|^2 over the fate region's tokens of the last latent frame, by sigma "
          f"(teacher grid, {args.sigma_steps} steps, shift {sc.teacher_shift:g}); own: each clip's "
          f"own noisy latents, plan: the scripted clip's under both plans")
    print(f"{'task':>13} {'kind':>11} {'start':>5} {'n':>3}      "
          + " ".join(f"{s:5.3f}" for s in sigmas))
    for (task, kind, start), found in sorted(rows.items()):
        own_mean = np.mean([o for o, _ in found], axis=0)
        plan_mean = np.mean([p for _, p in found], axis=0)
        head = f"{task:>13} {kind:>11} {start:>5} {len(found):>3}"
        print(f"{head} own  " + " ".join(f"{v:+5.2f}" for v in own_mean))
        print(f"{'':>13} {'':>11} {'':>5} {'':>3} plan " + " ".join(f"{v:+5.2f}" for v in plan_mean))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
