"""The auxiliary depth branch (paper, section 3.3).

For an RGB transformer with N blocks, the last M blocks are replicated (`DepthBranch.blocks`, each
initialised from its RGB counterpart by `init_from_rgb`), the first N - M blocks stay a shared
trunk, and the trunk output initialises both pathways. At every adapted layer j the depth block
reads the RGB representation of the same layer one way: its self-attention attends over its own
keys/values concatenated with the RGB block's keys/values K_rgb^j, V_rgb^j (after the q/k norm and
the rotary embedding). Nothing flows back: the RGB blocks never see depth tokens, so the RGB output
is bit-identical with the branch on or off, and depth is optional at inference.

At initialisation (depth blocks copied from the RGB blocks), the depth tokens equal the RGB tokens
layer by layer, and attending over the duplicated keys [K; K] with values [V; V] gives exactly the
plain attention, so the depth head starts out predicting what the RGB head predicts.

A dedicated head (`norm_out`, `proj_out`, `scale_shift_table`, as Wan's output head) maps the final
depth tokens to the depth latent z^d = E(depth replicated to 3 channels) of the same frozen VAE; the
latent-space MSE of section 3.3 is the training code's job.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from diffusers.models.normalization import FP32LayerNorm
from torch import nn

__all__ = ["DepthBranch"]


class DepthBranch(nn.Module):
    """M replicated tail blocks plus an output head; see the module docstring."""

    def __init__(
        self,
        num_blocks: int,
        make_block: Callable[[], nn.Module],
        inner_dim: int,
        out_features: int,
        eps: float,
    ):
        super().__init__()
        self.blocks = nn.ModuleList([make_block() for _ in range(num_blocks)])
        self.norm_out = FP32LayerNorm(inner_dim, eps, elementwise_affine=False)
        self.proj_out = nn.Linear(inner_dim, out_features)
        self.scale_shift_table = nn.Parameter(torch.randn(1, 2, inner_dim) / math.sqrt(inner_dim))

    @torch.no_grad()
    def init_from_rgb(self, rgb_blocks: nn.ModuleList, proj_out: nn.Linear,
                      scale_shift_table: torch.Tensor) -> None:
        """Copy the last M RGB blocks and the RGB output head into the branch."""
        tail = list(rgb_blocks)[len(rgb_blocks) - len(self.blocks):]
        for depth_block, rgb_block in zip(self.blocks, tail, strict=True):
            depth_block.load_state_dict(rgb_block.state_dict())
        self.proj_out.load_state_dict(proj_out.state_dict())
        self.scale_shift_table.copy_(scale_shift_table)
