"""What a wider autoencoder costs on this machine: training step and decode time per base width.

    python -m bench.vae_width                          # sim-small's VAE at base widths 12, 24, 32
    python -m bench.vae_width --widths 12 48 --batch-size 2 --steps 3 --threads 2

For each base width (``VAEConfig.base_dim``; every other field is the preset's, so the latent
interface the transformer sees, 16 channels at 8x spatial and 4x temporal, is unchanged) it
builds a randomly initialised `AutoencoderKLWan` and times, after one warm-up step, an AdamW
training step of the trainer's VAE-stage loss (L1 + MSE + KL, plus the object term at
``--object-weight``; encode and decode) on synthetic masked clips of the preset's size, and the
decode of one window's latents (part of every rollout).
It prints the parameter count, seconds per step and per decode. The weights are random: this
measures cost, not quality.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import torch

from bench import positive_int
from model.config import preset
from model.data import SyntheticClips
from model.errors import ModelConfigError
from model.trainer import TrainConfig, _vae_loss
from model.vae import build_vae, frames_to_video


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="sim-small")
    parser.add_argument("--widths", type=int, nargs="+", default=[12, 24, 32])
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per width")
    parser.add_argument("--threads", type=positive_int, default=2)
    parser.add_argument("--object-weight", type=float, default=3.0,
                        help="the VAE stage's --vae-object-weight (default 3, as round H)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.batch_size < 1 or any(w < 1 for w in args.widths):
        parser.error("--steps, --batch-size and every width must be >= 1")
    if not args.object_weight >= 0:
        parser.error(f"--object-weight {args.object_weight}: expected a number >= 0")
    try:
        mc = preset(args.preset)
    except ModelConfigError as exc:
        parser.error(f"--preset: {exc}")
    torch.set_num_threads(args.threads)
    clips = SyntheticClips(args.batch_size, frames=mc.max_frames, height=mc.height,
                           width=mc.width, arms=len(mc.arm_names))
    rows = list(range(args.batch_size))
    config = TrainConfig(stage="vae", model=args.preset, vae_object_weight=args.object_weight)
    cpu = torch.device("cpu")
    print(f"{args.preset}: clips of {mc.max_frames} frames at {mc.height}x{mc.width}, batch "
          f"{args.batch_size}, torch threads: {args.threads}")
    for width in args.widths:
        torch.manual_seed(0)
        vae: Any = build_vae(dataclasses.replace(mc.vae, base_dim=width))  # diffusers module
        params = sum(p.numel() for p in vae.parameters())
        opt = torch.optim.AdamW(vae.parameters(), lr=1e-4)
        times = []
        for step in range(args.steps + 1):
            t0 = time.perf_counter()
            loss, _ = _vae_loss(vae, clips, rows, config, cpu, step, rank=0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step:
                times.append(time.perf_counter() - t0)
        video = frames_to_video(clips[0].frames[None])
        with torch.no_grad():
            z1 = vae.encode(video).latent_dist.mean
            vae.decode(z1, return_dict=False)  # warm-up
            t0 = time.perf_counter()
            vae.decode(z1, return_dict=False)
            decode = time.perf_counter() - t0
        print(f"base width {width:3d}: {params:>10,d} parameters, training step "
              f"{sum(times) / len(times):6.2f} s, decode of one window {decode:5.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
