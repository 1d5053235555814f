"""The PRoPE action branch (paper, section 3.2, eq. 3-4), one per transformer block.

A parallel self-attention with its own q/k/v/o projections (q/k RMS-normalised across heads, as in
Wan). Its heads are split into one contiguous group per arm; for token i in latent frame n(i) and a
head of arm k's group, D_i = I_{d_h/4} (x) A_{n(i)}^k (block diagonal with 4x4 blocks A) and (eq. 3)

    Q'_i = D_i^T Q_i,   K'_i = D_i^-1 K_i,   V'_i = D_i^-1 V_i,   O_i = D_i [Attn(Q', K', V')]_i,

so the logit between tokens i and j is Q_i^T D_i D_j^-1 K_j: only relative motion enters, and
replacing every A by A M (one invertible M) leaves the logits unchanged. Attention runs through
PyTorch's `scaled_dot_product_attention` (fast kernels apply). Then (eq. 4) the gripper bias
b_t^k = W_g g_t^k + b_g (one adapter shared by the arms, one width-|H_k| d_h vector per arm and
latent frame, broadcast over the frame's spatial tokens) is added to arm k's heads, and the output
projection maps back to the model width. The paper's b_t^k has no head index, which reads as one
d_h vector repeated over arm k's heads. Here each head has its own, which contains that case
(|H_k| - 1 more d_h vectors in W_g and b_g); the shipped weights use it (their heads' vectors
differ), so it stays. `to_out` and the gripper adapter are zero-initialised, so
a fresh branch is silent; the block adds the branch output to the pretrained self-attention output
before the block's gate (as the authors' DreamX-World code does). Optionally
(`ActionConfig.gripper_gate`, not in the paper) the attention output is also scaled per channel
by 1 + W_s g_t^k before the bias, zero-initialised as well: eq. 4's bias is the same on every
spatial token of a frame, the gate scales outputs that differ from token to token.

Design notes: the branch carries no rotary embedding (the paper's D has only the action transform;
spatial position comes from the pretrained path it is added to). Its width is configurable
(`ActionConfig.heads`, `ActionConfig.head_dim`); the presets use the trunk's full width.
The row-vector form used below: for a row q (1x4), (A^T q^T)^T = q A, (A^-1 k^T)^T = k A^-T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import nn

from model.actions import latent_actions, missing_arms
from model.errors import ModelInputError

__all__ = ["ActionInputs", "PRoPEBranch"]


@dataclass(frozen=True, slots=True)
class ActionInputs:
    """Latent-aligned actions for a batch: A, its inverse, and g, as tensors."""

    A: torch.Tensor
    """(B, arms, F, 4, 4)."""
    A_inv: torch.Tensor
    """(B, arms, F, 4, 4), the inverse of A (computed in float64 before casting)."""
    g: torch.Tensor
    """(B, arms, F) gripper openings."""

    @classmethod
    def from_arrays(
        cls,
        A: NDArray[np.float64] | torch.Tensor,
        g: NDArray[np.float64] | torch.Tensor,
        *,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> ActionInputs:
        """From A (B, arms, F, 4, 4) and g (B, arms, F); the inverse is taken in float64."""
        a64 = torch.as_tensor(np.asarray(A) if not isinstance(A, torch.Tensor) else A,
                              dtype=torch.float64)
        g64 = torch.as_tensor(np.asarray(g) if not isinstance(g, torch.Tensor) else g,
                              dtype=torch.float64)
        if a64.ndim != 5 or a64.shape[-2:] != (4, 4):
            raise ModelInputError(f"A: expected shape (B, arms, F, 4, 4), got {tuple(a64.shape)}")
        if tuple(g64.shape) != tuple(a64.shape[:3]):
            raise ModelInputError(f"g: expected shape {tuple(a64.shape[:3])} (B, arms, F), "
                                  f"got {tuple(g64.shape)}")
        inv = torch.linalg.inv(a64)
        return cls(A=a64.to(device=device, dtype=dtype), A_inv=inv.to(device=device, dtype=dtype),
                   g=g64.to(device=device, dtype=dtype))

    @classmethod
    def from_plans(
        cls,
        poses: NDArray[np.floating],
        grippers: NDArray[np.floating],
        *,
        epsilon: float = 1e-6,
        temporal_factor: int = 4,
        gripper_offset_m: float = 0.0,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> ActionInputs:
        """From world-frame plans (B, arms, T, 4, 4) and grippers (B, arms, T): eq. 1-2 per plan,
        missing arms (identity poses with g = 0) detected, aligned with the latent frames
        (``gripper_offset_m``: `ActionConfig.gripper_offset_m`)."""
        seqs = [
            latent_actions(p, g, present=missing_arms(p, g), epsilon=epsilon,
                           temporal_factor=temporal_factor, gripper_offset_m=gripper_offset_m)
            for p, g in zip(np.asarray(poses, dtype=np.float64),
                            np.asarray(grippers, dtype=np.float64), strict=True)
        ]
        return cls.from_arrays(np.stack([s.A for s in seqs]), np.stack([s.g for s in seqs]),
                               device=device, dtype=dtype)

    @property
    def num_frames(self) -> int:
        """Latent frames F."""
        return int(self.A.shape[2])

    def repeat(self, n: int) -> ActionInputs:
        """Each batch element repeated n times (interleaved), e.g. for classifier-free guidance."""
        return ActionInputs(A=self.A.repeat_interleave(n, 0),
                            A_inv=self.A_inv.repeat_interleave(n, 0),
                            g=self.g.repeat_interleave(n, 0))


class PRoPEBranch(nn.Module):
    """Arm-grouped PRoPE attention with the gripper bias (eq. 3-4); silent at initialisation."""

    def __init__(self, dim: int, heads: int, head_dim: int, num_arms: int, eps: float = 1e-6,
                 *, gripper_gate: bool = False):
        super().__init__()
        if heads % num_arms != 0 or head_dim % 4 != 0:
            raise ModelInputError(f"PRoPEBranch: heads {heads} must be a multiple of num_arms "
                                  f"{num_arms} and head_dim {head_dim} a multiple of 4")
        self.heads = heads
        self.head_dim = head_dim
        self.num_arms = num_arms
        self.heads_per_arm = heads // num_arms
        inner = heads * head_dim
        self.to_q = nn.Linear(dim, inner, bias=True)
        self.to_k = nn.Linear(dim, inner, bias=True)
        self.to_v = nn.Linear(dim, inner, bias=True)
        self.norm_q = nn.RMSNorm(inner, eps=eps, elementwise_affine=True)
        self.norm_k = nn.RMSNorm(inner, eps=eps, elementwise_affine=True)
        self.gripper = nn.Linear(1, self.heads_per_arm * head_dim, bias=True)
        self.gripper_gate = (nn.Linear(1, self.heads_per_arm * head_dim, bias=True)
                             if gripper_gate else None)
        self.to_out = nn.Linear(inner, dim, bias=True)
        self.reset_output()

    @torch.no_grad()
    def reset_output(self) -> None:
        """Zero the output projection and the gripper adapters: the branch contributes nothing
        (and the gate, if any, is the identity)."""
        for layer in (self.to_out, self.gripper, self.gripper_gate):
            if layer is not None:
                layer.weight.zero_()
                layer.bias.zero_()

    def _grouped(self, x: torch.Tensor, frames: int) -> torch.Tensor:
        # (B, L, heads * d) -> (B, F, S, arms, heads_per_arm, d / 4, 4)
        b, L, _ = x.shape
        return x.view(b, frames, L // frames, self.num_arms, self.heads_per_arm,
                      self.head_dim // 4, 4)

    @staticmethod
    def _per_token(m: torch.Tensor) -> torch.Tensor:
        # (B, arms, F, 4, 4) -> (B, F, 1, arms, 1, 4, 4), broadcast over tokens and heads
        return m.permute(0, 2, 1, 3, 4).unsqueeze(2).unsqueeze(4)

    def transformed_qkv(
        self, x: torch.Tensor, actions: ActionInputs
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Q', K', V' of eq. 3 as (B, heads, L, head_dim); tokens are frame-major (F, h, w)."""
        b, L, _ = x.shape
        frames = actions.num_frames
        if L % frames != 0 or actions.A.shape[0] != b or actions.A.shape[1] != self.num_arms:
            raise ModelInputError(
                f"PRoPE branch: actions of shape {tuple(actions.A.shape)} do not fit {L} tokens in "
                f"a batch of {b}: expected ({b}, {self.num_arms}, F, 4, 4) with L divisible by F")
        a = self._per_token(actions.A.to(x.dtype))
        a_inv_t = self._per_token(actions.A_inv.to(x.dtype)).transpose(-1, -2)
        q = self._grouped(self.norm_q(self.to_q(x)), frames) @ a  # D^T Q
        k = self._grouped(self.norm_k(self.to_k(x)), frames) @ a_inv_t  # D^-1 K
        v = self._grouped(self.to_v(x), frames) @ a_inv_t  # D^-1 V
        # (B, F, S, arms, hpa, d/4, 4) -> (B, heads, L, d)
        return tuple(  # type: ignore[return-value]
            t.reshape(b, L, self.heads, self.head_dim).transpose(1, 2) for t in (q, k, v)
        )

    def forward(self, x: torch.Tensor, actions: ActionInputs) -> torch.Tensor:
        """x (B, L, dim) modulated tokens -> (B, L, dim) branch output (eq. 3, eq. 4, to_out)."""
        b, L, _ = x.shape
        frames = actions.num_frames
        q, k, v = self.transformed_qkv(x, actions)
        o = F.scaled_dot_product_attention(q, k, v, dropout_p=0.0, is_causal=False)
        # (B, heads, L, d) -> (B, F, S, arms, hpa, d/4, 4); O = D [Attn]
        o = self._grouped(o.transpose(1, 2).reshape(b, L, -1), frames)
        o = o @ self._per_token(actions.A.to(x.dtype)).transpose(-1, -2)
        # eq. 4: per-arm, per-frame bias on the arm's heads:
        # (B, arms, F, hpa * d) -> (B, F, 1, arms, hpa * d)
        g = actions.g.to(x.dtype).unsqueeze(-1)
        bias = self.gripper(g).permute(0, 2, 1, 3).unsqueeze(2)
        s = L // frames
        o = o.reshape(b, frames, s, self.num_arms, -1)
        if self.gripper_gate is not None:  # optional: 1 + W_s g, per channel of the arm's heads
            o = o * (1.0 + self.gripper_gate(g).permute(0, 2, 1, 3).unsqueeze(2))
        o = o + bias
        return self.to_out(o.reshape(b, L, self.heads * self.head_dim))
