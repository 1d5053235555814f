"""Held-out reconstruction PSNR per frame of a video autoencoder, against copying frame 0.

    python -m bench.vae_recon --dataset data/ds_heldout --model runs/vae/model
    python -m bench.vae_recon --dataset data/ds_heldout --model runs/vae/model \
        --weights runs/vae/checkpoints/step-0000300/ema.safetensors   # a training checkpoint

Encodes and decodes `--clips` clips of the model's horizon (spread evenly over the dataset) and
prints the mean PSNR (dB, 0-255 frames) of each frame, then the copy-observation PSNR of frames
1..T (clips whose frames do not change are left out of that mean). The causal VAE encodes frame
0 alone and then steps of 4 frames; a per-frame table shows which latent steps reconstruct well.
Where the dataset has object masks, the PSNR over the object's pixels (the mask grown by 2
pixels, all frames) is printed too: the object is well under 1 % of a frame, so the whole-frame
figure says little about whether the autoencoder keeps it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from bench import positive_int, require_paths


def _psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame PSNR of (T, H, W, 3) frames; inf for identical frames."""
    mse = ((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean(axis=(1, 2, 3))
    with np.errstate(divide="ignore"):
        return np.asarray(10 * np.log10(255.0**2 / mse))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="held-out LeRobot dataset")
    parser.add_argument("--model", type=Path, required=True, help="model checkpoint folder")
    parser.add_argument("--weights", type=Path, default=None,
                        help="VAE weights to load instead (a training checkpoint's "
                             "ema.safetensors or weights.safetensors)")
    parser.add_argument("--clips", type=positive_int, default=8)
    parser.add_argument("--camera", default=None,
                        help="default: the camera the model was trained on (angle if none)")
    parser.add_argument("--threads", type=positive_int, default=1)
    from dreamx_phi_ros.trained_on import camera_of

    args = parser.parse_args(argv)
    require_paths(parser, dataset=args.dataset, model=args.model, weights=args.weights)
    args.camera = camera_of(args.model, args.camera)

    from dreamx_phi_ros.evaluation.metrics import object_psnr
    from dreamx_phi_ros.train import LeRobotClips
    from model.checkpoint import load_checkpoint
    from model.vae import frames_to_video, video_to_frames

    torch.set_num_threads(args.threads)
    parts = load_checkpoint(args.model)
    vae = parts.vae.vae.eval()
    if args.weights is not None:
        state = {k.removeprefix("vae."): v for k, v in load_file(str(args.weights)).items()}
        vae.load_state_dict(state)
    mc = parts.config
    source = LeRobotClips(args.dataset, frames=mc.max_frames - 1, stride=1, cameras=[args.camera],
                          size=(mc.height, mc.width))
    rows = np.unique(np.linspace(0, len(source) - 1, args.clips).round().astype(int))
    recon, copy, obj = [], [], []
    with torch.no_grad():
        for row in rows:
            clip = source[int(row)]
            frames = clip.frames
            video = frames_to_video(frames[None])
            out = video_to_frames(vae.decode(vae.encode(video).latent_dist.mean,
                                             return_dict=False)[0])[0]
            recon.append(_psnr(out, frames))
            copy.append(_psnr(np.repeat(frames[:1], len(frames), axis=0), frames)[1:])
            if clip.mask is not None:
                value = object_psnr(out, frames, clip.mask)
                if value is not None:
                    obj.append(value)
    per_frame = np.mean(recon, axis=0)
    moving = [c for c in copy if np.isfinite(c).all()]
    print(f"{len(rows)} clips of {mc.max_frames} frames from {args.dataset}")
    print("reconstruction PSNR per frame: " + " ".join(f"{v:.1f}" for v in per_frame))
    print(f"reconstruction PSNR frames 1..T: {per_frame[1:].mean():.2f} dB "
          f"(frame 0: {per_frame[0]:.2f} dB)")
    if obj:
        print(f"reconstruction PSNR over the object's pixels: {np.mean(obj):.2f} dB "
              f"({len(obj)} clips with a mask)")
    if moving:
        print(f"copy-observation PSNR frames 1..T: {np.mean(moving):.2f} dB "
              f"({len(moving)} clips that move)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
