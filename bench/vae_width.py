"""What a wider autoencoder costs on this machine: training step and decode time per base width.

    python -m bench.vae_width                          # sim-small's VAE at base widths 12, 24, 32
    python -m bench.vae_width --widths 12 48 --batch-size 2 --steps 3 --threads 2

For each base width (``VAEConfig.base_dim``; every other field is the preset's, so the latent
interface the transformer sees, 16 channels at 8x spatial and 4x temporal, is unchanged) it
builds a randomly initialised `AutoencoderKLWan` and times, after one warm-up step, an AdamW
training step of the VAE stage's reconstruction loss (L1 + MSE, encode and decode, on random
clips of the preset's size) and the decode of one window's latents (part of every rollout).
It prints the parameter count, seconds per step and per decode. The weights are random: this
measures cost, not quality.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import torch
import torch.nn.functional as F

from model.config import preset
from model.vae import build_vae


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="sim-small")
    parser.add_argument("--widths", type=int, nargs="+", default=[12, 24, 32])
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per width")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.batch_size < 1 or any(w < 1 for w in args.widths):
        parser.error("--steps, --batch-size and every width must be >= 1")
    torch.set_num_threads(args.threads)
    mc = preset(args.preset)
    shape = (args.batch_size, 3, mc.max_frames, mc.height, mc.width)
    print(f"{args.preset}: clips of {mc.max_frames} frames at {mc.height}x{mc.width}, batch "
          f"{args.batch_size}, torch threads: {args.threads}")
    for width in args.widths:
        torch.manual_seed(0)
        vae: Any = build_vae(dataclasses.replace(mc.vae, base_dim=width))  # diffusers module
        params = sum(p.numel() for p in vae.parameters())
        opt = torch.optim.AdamW(vae.parameters(), lr=1e-4)
        video = torch.rand(shape) * 2 - 1
        times = []
        for step in range(args.steps + 1):
            t0 = time.perf_counter()
            z = vae.encode(video).latent_dist.mean
            recon = vae.decode(z, return_dict=False)[0]
            loss = (recon - video).abs().mean() + F.mse_loss(recon, video)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step:
                times.append(time.perf_counter() - t0)
        with torch.no_grad():
            z1 = vae.encode(video[:1]).latent_dist.mean
            vae.decode(z1, return_dict=False)  # warm-up
            t0 = time.perf_counter()
            vae.decode(z1, return_dict=False)
            decode = time.perf_counter() - t0
        print(f"base width {width:3d}: {params:>10,d} parameters, training step "
              f"{sum(times) / len(times):6.2f} s, decode of one window {decode:5.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
