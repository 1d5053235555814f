"""Video VAE helpers on diffusers' `AutoencoderKLWan` (the Wan2.2 variant for the full size).

`VideoVAE` wraps the autoencoder with the latent normalisation Wan uses, z = (mu - mean) / std, and
converts pixels: uint8 (H, W, 3) frames <-> float videos (B, 3, T, H, W) in [-1, 1]. Encoding
takes the posterior mode (the `argmax` of Wan's pipelines). The causal VAE maps T = 4n + 1 frames
to n + 1 latent frames (latent 0 = frame 0 alone), see `model.actions` for the horizon alignment.

Depth videos are replicated to 3 channels and encoded by the same frozen VAE (section 3.3):
`encode_depth`.

Sizes: the full size uses Wan2.2's VAE (base 160, decoder base 256, z 48, 16x spatial). Decode
dominates CPU latency, so `sim-small` uses a residual patch-2 VAE with 12 base channels, 2
downsampling stages (8x spatial, 4x temporal) and 16 latent channels (see `model.config`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from diffusers import AutoencoderKLWan
from numpy.typing import NDArray
from torch import nn

from model.config import VAEConfig

__all__ = ["VideoVAE", "build_vae", "frames_to_video", "video_to_frames"]


def build_vae(config: VAEConfig) -> nn.Module:
    """A randomly initialised `AutoencoderKLWan` with this configuration."""
    vae: Any = AutoencoderKLWan(**config.diffusers_kwargs())
    return vae


def frames_to_video(frames: NDArray[np.uint8], *, device: torch.device | str = "cpu",
                    dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """uint8 frames (..., T, H, W, 3) -> float (..., 3, T, H, W) in [-1, 1]."""
    x = torch.as_tensor(np.ascontiguousarray(frames)).to(device=device, dtype=dtype)
    x = x / 127.5 - 1.0
    return x.movedim(-1, -4)


def video_to_frames(video: torch.Tensor) -> NDArray[np.uint8]:
    """float (..., 3, T, H, W) in [-1, 1] -> uint8 frames (..., T, H, W, 3), rounded."""
    x = ((video.detach().float().clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
    return x.movedim(-4, -1).cpu().numpy()


class VideoVAE(nn.Module):
    """AutoencoderKLWan plus latent normalisation; frozen in the world model."""

    def __init__(self, config: VAEConfig, vae: nn.Module | None = None):
        super().__init__()
        self.config = config
        self.vae: Any = vae if vae is not None else build_vae(config)
        """The diffusers AutoencoderKLWan."""
        mean = torch.tensor(config.latents_mean or [0.0] * config.z_dim).view(1, -1, 1, 1, 1)
        std = torch.tensor(config.latents_std or [1.0] * config.z_dim).view(1, -1, 1, 1, 1)
        self.register_buffer("latents_mean", mean, persistent=False)
        self.register_buffer("latents_std", std, persistent=False)

    @property
    def temporal_factor(self) -> int:
        """Frames per latent frame after the first."""
        return self.config.scale_factor_temporal

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """(B, 3, T, H, W) in [-1, 1], T = 4n + 1 -> normalised latents (B, z, n + 1, h, w)."""
        dtype = next(self.vae.parameters()).dtype
        mu = self.vae.encode(video.to(dtype)).latent_dist.mode()
        std, mean = self.get_buffer("latents_std"), self.get_buffer("latents_mean")
        return ((mu - mean.to(mu)) / std.to(mu)).to(video.dtype)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Normalised latents (B, z, n + 1, h, w) -> video (B, 3, 4n + 1, H, W) in [-1, 1]."""
        dtype = next(self.vae.parameters()).dtype
        std, mean = self.get_buffer("latents_std"), self.get_buffer("latents_mean")
        z = latents.to(dtype) * std.to(dtype) + mean.to(dtype)
        return self.vae.decode(z, return_dict=False)[0].to(latents.dtype)

    def encode_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """Depth (B, 1, T, H, W) scaled to [-1, 1] -> the depth latent z^d of section 3.3."""
        return self.encode(depth.expand(-1, 3, -1, -1, -1))
