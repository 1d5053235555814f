"""Widen a trained video VAE without changing what it computes (a Net2Net-style embedding).

`widen_vae` copies a trained `AutoencoderKLWan` into one with more channels per layer (a larger
`base_dim` and/or `decoder_base_dim`; every other field equal). Each old channel keeps its
weights; each new channel starts with zero weights *into* it and zero bias, so its activation is
exactly 0, while the weights *out of* it into old channels keep their fresh random values. The
widened VAE therefore encodes and decodes as the old one (to float rounding), its latent space
(and the transformer trained on it) stays valid, and training can still grow the new channels:
the gradient reaches their incoming weights through the random outgoing ones.

Three places are not a plain "old channels first" copy, and are handled here:

- `WanRMS_norm` multiplies by sqrt(C); the old gammas are scaled by sqrt(C_old / C_new) so zero
  new channels leave the norm unchanged.
- The single-head attention's `to_qkv` stacks q, k and v along its output channels, and
  `upsample3d`'s `time_conv` stacks two frames: both are copied chunk by chunk. q is scaled by
  sqrt(C_new / C_old) because the attention divides by sqrt(C).
- `AvgDown3D` / `DupUp3D` (the residual shortcuts) group channels in blocks whose order keeps old
  channels before new ones, so they need no change.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from model.config import VAEConfig
from model.errors import ModelError
from model.vae import build_vae

__all__ = ["WidenError", "widen_vae"]


class WidenError(ModelError):
    """The two VAE configurations differ in more than their widths."""


def _chunks(key: str, dim: int) -> int:
    """How many stacked blocks a parameter's dimension holds (1: a plain channel axis)."""
    if dim != 0:
        return 1
    if ".to_qkv." in key:
        return 3
    if ".upsampler.time_conv." in key:
        return 2
    return 1


def _index_map(old: int, new: int, chunks: int) -> torch.Tensor:
    """Where old index i lands: block i // m_old keeps its offset i % m_old in blocks of m_new."""
    m_old, m_new = old // chunks, new // chunks
    i = torch.arange(old)
    return (i // m_old) * m_new + i % m_old


def _embed(key: str, old: torch.Tensor, fresh: torch.Tensor) -> torch.Tensor:
    """``old`` placed into a tensor of ``fresh``'s shape as the module docstring describes."""
    if old.shape == fresh.shape and not key.endswith(".gamma"):
        return old.clone()
    if old.dim() != fresh.dim():
        raise WidenError(f"{key}: {tuple(old.shape)} cannot be widened to {tuple(fresh.shape)}")
    maps = []
    for d, (o, n) in enumerate(zip(old.shape, fresh.shape, strict=True)):
        k = _chunks(key, d)
        if n < o or o % k or n % k:
            raise WidenError(f"{key}: dimension {d} of {tuple(old.shape)} cannot be widened to "
                             f"{tuple(fresh.shape)}")
        maps.append(_index_map(o, n, k))
    out = fresh.detach().clone()
    if key.endswith(".gamma"):
        factor = math.sqrt(old.shape[0] / fresh.shape[0])
        out.fill_(factor)
        out[maps[0]] = old * factor
        return out
    # Channels that the layer *produces* and the old one did not: zero rows (and zero bias).
    new_rows = torch.ones(fresh.shape[0], dtype=torch.bool)
    new_rows[maps[0]] = False
    out[new_rows] = 0
    values = old.clone()
    if ".to_qkv." in key:  # q is the first of the three blocks; attention divides by sqrt(C)
        c_old, c_new = old.shape[0] // 3, fresh.shape[0] // 3
        values[:c_old] *= math.sqrt(c_new / c_old)
    out[torch.meshgrid(*maps, indexing="ij")] = values
    return out


def widen_vae(vae: nn.Module, old: VAEConfig, new: VAEConfig, *, seed: int = 0) -> nn.Module:
    """A VAE of config ``new`` that computes what ``vae`` (of config ``old``) computes.

    ``new`` may raise ``base_dim`` and ``decoder_base_dim`` (None: the encoder's); all other
    fields, the latent statistics included, must be ``old``'s. ``seed`` draws the new channels'
    outgoing weights (the diffusers default initialisation).
    """
    def widths(c: VAEConfig) -> tuple[int, int]:
        return c.base_dim, c.decoder_base_dim or c.base_dim

    same = dataclasses.replace(new, base_dim=old.base_dim, decoder_base_dim=old.decoder_base_dim)
    if same != old:
        raise WidenError("the widened VAE config may differ from the old one only in base_dim "
                         "and decoder_base_dim")
    if any(n < o for n, o in zip(widths(new), widths(old), strict=True)):
        raise WidenError(f"base_dim / decoder_base_dim {widths(new)} are narrower than the old "
                         f"VAE's {widths(old)}")
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        wide = build_vae(new)
    dtype = next(vae.parameters()).dtype
    if next(wide.parameters()).dtype != dtype:
        wide = wide.to(dtype)
    state = vae.state_dict()
    target = wide.state_dict()
    if state.keys() != target.keys():
        raise WidenError("the two VAEs do not have the same layers")
    with torch.no_grad():
        for key, fresh in target.items():
            fresh.copy_(_embed(key, state[key], fresh))
    return wide
