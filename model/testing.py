"""Small reference networks with the velocity-model interface, for tests and benchmarks.

:class:`TinyVelocityNet` is called like the world model's training adapter,
``net(latents (B, C, F, H, W), sigma (B,), cond) -> velocity``, keeps latent frame 0 as clean
conditioning (its tokens get timestep 0, as under TI2V) and exposes ``blocks`` (an
``nn.ModuleList``) for feature taps. It lets the objectives and the distillation be tested in
milliseconds without the transformer.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

__all__ = ["TinyVelocityNet"]


def _timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    args = t.float()[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class _Block(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.mix = nn.Linear(width, width)  # token mixing across the whole clip (mean token)
        self.mlp = nn.Sequential(
            nn.Linear(width, 2 * width), nn.SiLU(), nn.Linear(2 * width, width)
        )
        self.mod = nn.Linear(width, 2 * width)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        scale, shift = self.mod(emb).chunk(2, dim=-1)  # (B, N, D) each
        h = self.norm(x) * (1 + scale) + shift
        h = h + self.mix(h.mean(dim=1, keepdim=True))
        return x + self.mlp(h)


class TinyVelocityNet(nn.Module):
    """A per-token MLP denoiser with global mixing, timestep and condition modulation."""

    def __init__(self, *, channels: int, grid: tuple[int, int, int], width: int = 32,
                 cond_dim: int = 0, num_blocks: int = 2) -> None:
        super().__init__()
        self.channels, self.grid, self.width = channels, grid, width
        n = grid[0] * grid[1] * grid[2]
        self.inp = nn.Linear(channels, width)
        self.pos = nn.Parameter(torch.randn(1, n, width) * 0.02)
        self.t_emb = nn.Linear(64, width)
        self.c_emb = nn.Linear(cond_dim, width) if cond_dim else None
        self.blocks = nn.ModuleList(_Block(width) for _ in range(num_blocks))
        self.out = nn.Linear(width, channels)

    def forward(self, latents: torch.Tensor, sigma: torch.Tensor, cond: Any = None) -> torch.Tensor:
        b, c, f, h, w = latents.shape
        x = latents.permute(0, 2, 3, 4, 1).reshape(b, f * h * w, c)  # (B, N, C)
        # Per-token timesteps: latent frame 0 is clean conditioning (timestep 0).
        t = (sigma.float() * 1000.0).view(b, 1, 1, 1).expand(b, f, h, w).clone()
        t[:, 0] = 0.0
        emb = self.t_emb(_timestep_embedding(t.reshape(b, -1), 64))  # (B, N, D)
        if self.c_emb is not None and cond is not None:
            emb = emb + self.c_emb(cond["vector"]).unsqueeze(1)
        x = self.inp(x) + self.pos
        for block in self.blocks:
            x = block(x, emb)
        v = self.out(x)  # (B, N, C)
        return v.reshape(b, f, h, w, c).permute(0, 4, 1, 2, 3)
