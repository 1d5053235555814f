"""A faster channel-first RMS norm for the VAE at inference on the CPU.

diffusers' ``WanRMS_norm`` normalises a (B, C, ...) tensor over its channels with
``F.normalize(x, dim=1)``. On the CPU, PyTorch's vector norm over that strided dimension is slow:
it was 21 % of a 17-frame sim-small decode (51 of 239 ms, one thread, oneDNN convolutions;
docs/budgets.md), while the same sum of squares written out, ``(x * x).sum(1)``, runs about ten
times faster on the decoder's shapes. This module swaps each channel-first ``WanRMS_norm``
instance's class for a subclass that computes

    x * rsqrt(max(sum_c x_c^2, eps^2)) * (scale * gamma) + bias,    eps = 1e-12,

which is ``F.normalize``'s ``x / max(||x||, eps)`` rearranged (outputs agree to float32
rounding). The subclass keeps the parameters, the state dict and ``isinstance``; a deep copy
keeps the class. Only float32 CPU tensors with autograd off take the new path; training, a GPU
and the half-precision types (which diffusers normalises in float32) run diffusers' own forward.
"""

from __future__ import annotations

import torch
from diffusers.models.autoencoders.autoencoder_kl_wan import WanRMS_norm
from torch import nn

__all__ = ["FastWanRMSNorm", "use_diffusers_rms_norm", "use_fast_rms_norm"]

_EPS_SQUARED = 1e-24  # F.normalize's eps = 1e-12, squared


class FastWanRMSNorm(WanRMS_norm):
    """``WanRMS_norm`` with the channel sum of squares written out at CPU inference."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (torch.is_grad_enabled() or not self.channel_first or x.device.type != "cpu"
                or x.dtype != torch.float32):
            return super().forward(x)
        inv_norm = (x * x).sum(1, keepdim=True).clamp_min_(_EPS_SQUARED).rsqrt_()
        out = (x * inv_norm).mul_(self.gamma * self.scale)  # a new tensor: in place is safe
        if isinstance(self.bias, torch.Tensor):  # diffusers' bias=False keeps the float 0.0
            out.add_(self.bias)
        return out


def use_fast_rms_norm(module: nn.Module) -> int:
    """Switch every channel-first ``WanRMS_norm`` inside ``module`` to :class:`FastWanRMSNorm`.

    Returns how many were switched; calling it again switches none twice."""
    switched = 0
    for m in module.modules():
        if type(m) is WanRMS_norm and m.channel_first:
            m.__class__ = FastWanRMSNorm
            switched += 1
    return switched


def use_diffusers_rms_norm(module: nn.Module) -> int:
    """Undo :func:`use_fast_rms_norm` (for comparisons); returns how many were switched back."""
    restored = 0
    for m in module.modules():
        if type(m) is FastWanRMSNorm:
            m.__class__ = WanRMS_norm  # type: ignore[assignment]
            restored += 1
    return restored
