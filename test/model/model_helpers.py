"""Seeded inputs shared by the model tests (imported by the test modules)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from model.actions import latent_actions, pose_matrices
from model.config import ModelConfig
from model.prope import ActionInputs


def random_poses(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return pose_matrices(rng.normal(size=(*shape, 3)), rng.normal(size=(*shape, 4)))


def tiny_inputs(cfg: ModelConfig, batch: int = 2, frames: int = 9, seed: int = 0
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, ActionInputs, np.ndarray]:
    """Latents, per-token timesteps, text states, actions and the world poses they came from."""
    from model.transformer import ti2v_timesteps

    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    f_lat = cfg.latent_frames(frames)
    h, w = cfg.latent_size
    latents = torch.randn(batch, cfg.vae.z_dim, f_lat, h, w, generator=g)
    t = torch.tensor([700.0, 300.0][:batch] + [500.0] * max(0, batch - 2))
    timestep = ti2v_timesteps(t, f_lat, cfg.tokens_per_frame())
    text = torch.randn(batch, cfg.text.max_tokens, cfg.text.dim, generator=g)
    poses = random_poses(rng, (batch, cfg.action.num_arms, frames))
    grips = rng.uniform(0, 1, size=(batch, cfg.action.num_arms, frames))
    seqs = [latent_actions(poses[b], grips[b]) for b in range(batch)]
    actions = ActionInputs.from_arrays(np.stack([s.A for s in seqs]), np.stack([s.g for s in seqs]))
    return latents, timestep, text, actions, poses


def assert_decode_gradients_unchanged(cfg: ModelConfig, switch: Callable[[torch.nn.Module], int]
                                      ) -> None:
    """A VAE decode's parameter gradients are the same after ``switch`` (an inference kernel)."""
    from model.checkpoint import build_model

    vae = build_model(cfg, seed=0).vae
    z = torch.randn(1, cfg.vae.z_dim, 2, *cfg.latent_size, generator=torch.Generator()
                    .manual_seed(1))
    vae.decode(z).square().mean().backward()
    want = [p.grad.clone() for p in vae.parameters() if p.grad is not None]
    vae.zero_grad(set_to_none=True)
    switch(vae)
    vae.decode(z).square().mean().backward()
    got = [p.grad for p in vae.parameters() if p.grad is not None]
    assert len(got) == len(want) > 0
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w)
