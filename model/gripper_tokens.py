"""Gripper tokens: a cross-attention from every spatial token to the gripper commands.

Not in the paper. Eq. 4's gripper bias b_t^k = W_g g_t^k + b_g is one vector per arm and latent
frame, added to every spatial token of that frame alike, so a command can shift the whole frame
but cannot, by itself, act at the fingers or the object. This module gives the command a way in
that each token chooses for itself, as Wan's text cross-attention does for the instruction.

For latent frame n (the queries' frame) and every arm k and latent frame m (the keys' frame),
one gripper token

    e_{n,m,k} = MLP(W_g g_m^k + E_arm[k] + E_dt[clip(m - n)]),

plus one learned null token that a query attends to when the command does not concern it. Each
spatial token i of frame n attends over its frame's tokens (2 F + 1 of them for two arms):

    out_i = W_o softmax(q_i K_n^T / sqrt(d)) V_n,   q_i = norm(W_q x_i),  K_n = norm(W_k e_n),

so how much of the command reaches a token depends on the token (the fingers, the object), and
E_dt tells it when the command is given relative to its own frame (a grasp closed before a lift).
`to_out` is zero-initialised: added to a trained checkpoint (`dreamx-phi model
with-gripper-tokens`), the module changes nothing until it is trained.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.errors import ModelInputError

__all__ = ["GripperTokenAttention"]


class GripperTokenAttention(nn.Module):
    """Per-token cross-attention to per-(arm, latent frame) gripper tokens; silent at init."""

    def __init__(self, dim: int, heads: int, num_arms: int, *, max_offset: int = 8,
                 eps: float = 1e-6):
        super().__init__()
        if dim % heads != 0:
            raise ModelInputError(f"GripperTokenAttention: dim {dim} is not a multiple of "
                                  f"heads {heads}")
        if max_offset < 1:
            raise ModelInputError(f"GripperTokenAttention: max_offset {max_offset} must be >= 1")
        self.heads = heads
        self.num_arms = num_arms
        self.max_offset = max_offset
        self.embed_g = nn.Linear(1, dim)
        self.arm = nn.Parameter(torch.randn(num_arms, dim) * 0.02)
        self.offset = nn.Parameter(torch.randn(2 * max_offset + 1, dim) * 0.02)
        self.null = nn.Parameter(torch.randn(dim) * 0.02)
        self.mlp = nn.Sequential(nn.SiLU(), nn.Linear(dim, dim))
        self.to_q = nn.Linear(dim, dim)
        self.to_k = nn.Linear(dim, dim)
        self.to_v = nn.Linear(dim, dim)
        self.norm_q = nn.RMSNorm(dim, eps=eps, elementwise_affine=True)
        self.norm_k = nn.RMSNorm(dim, eps=eps, elementwise_affine=True)
        self.to_out = nn.Linear(dim, dim)
        self.reset_output()

    @torch.no_grad()
    def reset_output(self) -> None:
        """Zero the output projection: the module contributes nothing."""
        self.to_out.weight.zero_()
        self.to_out.bias.zero_()

    def tokens(self, g: torch.Tensor) -> torch.Tensor:
        """g (B, arms, F) -> gripper tokens seen from each query frame, (B, F, arms * F + 1, dim):
        for query frame n, the tokens of every arm and frame m in that order, then the null."""
        b, arms, frames = g.shape
        if arms != self.num_arms:
            raise ModelInputError(f"gripper tokens: g has {arms} arms, the model {self.num_arms}")
        e = self.embed_g(g.unsqueeze(-1)) + self.arm.to(g.dtype)[None, :, None]  # (B, arms, F, d)
        steps = torch.arange(frames, device=g.device)
        dt = (steps[None, :] - steps[:, None]).clamp(-self.max_offset, self.max_offset)
        off = self.offset.to(g.dtype)[dt + self.max_offset]  # (F_query, F_key, d)
        tok = self.mlp(e[:, None] + off[None, :, None])  # (B, Fq, arms, Fk, d)
        tok = tok.reshape(b, frames, arms * frames, -1)
        null = self.null.to(g.dtype).expand(b, frames, 1, -1)
        return torch.cat([tok, null], dim=2)

    def forward(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """x (B, L, dim) tokens, frame-major (F, h, w); g (B, arms, F) -> (B, L, dim)."""
        b, L, dim = x.shape
        frames = g.shape[-1]
        if L % frames != 0 or g.shape[0] != b:
            raise ModelInputError(f"gripper tokens: g of shape {tuple(g.shape)} does not fit {L} "
                                  f"tokens in a batch of {b}")
        s, h = L // frames, self.heads
        tok = self.tokens(g.to(x.dtype))  # (B, F, J, d)
        j = tok.shape[2]
        q = self.norm_q(self.to_q(x)).view(b * frames, s, h, dim // h).transpose(1, 2)
        k = self.norm_k(self.to_k(tok)).view(b * frames, j, h, dim // h).transpose(1, 2)
        v = self.to_v(tok).view(b * frames, j, h, dim // h).transpose(1, 2)
        o = F.scaled_dot_product_attention(q, k, v, dropout_p=0.0, is_causal=False)
        return self.to_out(o.transpose(1, 2).reshape(b, L, dim))
