"""Route inference 3D convolutions through oneDNN on the CPU.

For a batch of one and the sim-small VAE's small inputs, PyTorch's CPU heuristic picks its native
``slow_conv3d`` kernel over oneDNN (mkldnn), and that kernel was 61 % of a 17-frame decode
(docs/budgets.md). The same convolution through ``aten.mkldnn_convolution`` gives the same
output (max difference 3e-6 on a whole decode) in less time. diffusers' ``WanCausalConv3d``
pads its input itself and then calls ``nn.Conv3d.forward``, which calls ``_conv_forward``; so
replacing ``_conv_forward`` on each instance changes the kernel without touching diffusers.

Only float32 CPU tensors with autograd off take the oneDNN path; anything else (training, a GPU,
bfloat16) falls through to PyTorch's own convolution.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

_MARK = "_dreamx_onednn"


def onednn_available() -> bool:
    """Whether this PyTorch build has oneDNN (mkldnn) enabled."""
    return bool(torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled)


def _onednn_forward(conv: nn.Conv3d
                    ) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor | None], torch.Tensor]:
    """A ``_conv_forward`` for ``conv`` (zero padding) that holds its geometry, not the module,
    so a deep copy of the module (the evaluation's action-blind model) computes with its own
    weights, which ``forward`` passes in."""
    stride = tuple(conv.stride)
    padding = tuple(int(p) for p in conv.padding)  # never a str: those are not switched
    dilation, groups = tuple(conv.dilation), conv.groups

    def forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if (torch.is_grad_enabled() or x.device.type != "cpu" or x.dtype != torch.float32
                or weight.dtype != torch.float32):
            return F.conv3d(x, weight, bias, stride, padding, dilation, groups)
        return torch.ops.aten.mkldnn_convolution(x.contiguous(), weight, bias, padding, stride,
                                                 dilation, groups)
    return forward


def use_onednn_conv3d(module: nn.Module) -> int:
    """Make every zero-padded ``nn.Conv3d`` inside ``module`` run through oneDNN at inference.

    Returns how many convolutions were switched (0 where the build has no oneDNN). Calling it
    again on the same modules switches nothing twice."""
    if not onednn_available():
        return 0
    switched = 0
    for m in module.modules():
        if (not isinstance(m, nn.Conv3d) or m.padding_mode != "zeros"
                or isinstance(m.padding, str) or getattr(m, _MARK, False)):
            continue
        m._conv_forward = _onednn_forward(m)  # type: ignore[method-assign,assignment]
        setattr(m, _MARK, True)
        switched += 1
    return switched


def use_native_conv3d(module: nn.Module) -> int:
    """Undo :func:`use_onednn_conv3d` (for comparisons); returns how many were switched back."""
    restored = 0
    for m in module.modules():
        if getattr(m, _MARK, False):
            del m._conv_forward
            delattr(m, _MARK)
            restored += 1
    return restored
