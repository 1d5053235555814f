"""V-JEPA relational alignment (seed, section 3.4, eq. 8-9) and the pluggable frozen video teachers.

For each sample b a frozen video teacher encodes the clip's future frames into tokens on its own
grid ``(T_t, H_t, W_t)``. The teacher tokens inside the object mask are selected, temporally
stratified (an even share of the budget per teacher frame) and capped at ``M_max``. The world
model's hidden tokens, on the latent token grid ``(F, H_q, W_q)``, are interpolated (trilinear,
in pixel-frame time and normalised image coordinates) to the same coordinates and mapped by a
trainable projector to the teacher's width. With both sides L2-normalised (rows of ``S_b``,
``Q_b``), ``ell_b = ||S_b S_b^T - Q_b Q_b^T||_1 / M_b^2`` (eq. 8): a Gram matrix does not depend on
the feature basis, so the model is not tied to the teacher's coordinates. Eq. 9 gates: a sample
counts only when ``M_b >= M_min`` and ``sigma_b <= sigma_max``;
``L = sum_b r_b ell_b / max(1, sum_b r_b)``.

Warm-up: for ``warmup_steps`` only the projector learns (the hidden state is detached); over
the next ``open_steps`` the gradient reaching the model is scaled linearly from 0 to 1
(``h = a h + (1 - a) stop_grad(h)``: same value, gradient times ``a``).

Teachers: :class:`TinyVideoTeacher` (a seeded frozen 3D-conv encoder; tests and runs without
V-JEPA weights) and :func:`load_vjepa2_teacher` (a local V-JEPA 2 folder in Hugging Face format,
read with ``transformers.VJEPA2Model``; nothing is downloaded).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import nn

from model.train_errors import TrainingConfigError, TrainingInputError

__all__ = [
    "JepaAlignment",
    "JepaConfig",
    "TinyVideoTeacher",
    "VJEPA2Teacher",
    "VideoTeacher",
    "gram_l1",
    "hidden_gradient_scale",
    "interpolate_tokens",
    "load_vjepa2_teacher",
    "stratified_select",
]


@dataclass(frozen=True, kw_only=True, slots=True)
class JepaConfig:
    """Hyper-parameters of the relational alignment (eq. 8-9)."""

    weight: float = 0.05
    """Weight of L_JEPA in the teacher's total loss; 0 turns it off."""
    max_tokens: int = 256
    """M_max: at most this many masked teacher tokens per sample."""
    min_tokens: int = 8
    """M_min: samples with fewer masked tokens are gated out (eq. 9)."""
    sigma_max: float = 0.8
    """sigma_max: samples noisier than this are gated out (eq. 9)."""
    mask_threshold: float = 0.0
    """A teacher token is inside the mask when the mask covers more than this fraction of it."""
    warmup_steps: int = 200
    """Projector-only phase: gradients stop at the model's hidden state."""
    open_steps: int = 200
    """Linear opening of the gradient to the model after the warm-up (0 = open at once)."""
    projector_hidden: int = 256
    """Width of the projector's hidden layer."""
    hidden_block: int = -1
    """Which transformer block's output is aligned (negative counts from the end)."""

    def __post_init__(self) -> None:
        checks = (
            ("weight", self.weight >= 0, ">= 0"),
            ("max_tokens", self.max_tokens >= 1, ">= 1"),
            ("min_tokens", 1 <= self.min_tokens <= self.max_tokens, "in [1, max_tokens]"),
            ("sigma_max", 0 < self.sigma_max <= 1, "in (0, 1]"),
            ("mask_threshold", 0 <= self.mask_threshold < 1, "in [0, 1)"),
            ("warmup_steps", self.warmup_steps >= 0, ">= 0"),
            ("open_steps", self.open_steps >= 0, ">= 0"),
            ("projector_hidden", self.projector_hidden >= 1, ">= 1"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise TrainingConfigError(
                    f"JepaConfig.{name} = {getattr(self, name)!r}; expected {expected}"
                )


# 1. Teachers --------------------------------------------------------------------------------------


@runtime_checkable
class VideoTeacher(Protocol):
    """A frozen video encoder.

    ``encode(video (B, T, 3, H, W) in [0, 1]) -> tokens (B, T / tubelet, Ht, Wt, D)``.
    """

    tubelet: int
    dim: int

    def encode(self, video: torch.Tensor) -> torch.Tensor: ...


class TinyVideoTeacher(nn.Module):
    """A small frozen encoder with seeded random weights: tubelet conv, GELU, linear.

    Random features still carry the appearance structure of the clip, which is what a relational
    (Gram) target needs in tests and in runs made without V-JEPA weights.
    """

    def __init__(self, *, dim: int = 32, patch: int = 8, tubelet: int = 2,
                 input_size: tuple[int, int] = (64, 64), seed: int = 0) -> None:
        super().__init__()
        self.dim, self.patch, self.tubelet, self.input_size = dim, patch, tubelet, input_size
        generator = torch.Generator().manual_seed(seed)
        self.proj = nn.Conv3d(3, dim, kernel_size=(tubelet, patch, patch),
                              stride=(tubelet, patch, patch))
        self.out = nn.Linear(dim, dim)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=generator) * (0.5 / math.sqrt(p[0].numel())))
        self.requires_grad_(False)
        self.eval()

    @torch.no_grad()
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        b, t = video.shape[:2]
        t = t - t % self.tubelet
        x = video[:, :t].flatten(0, 1).float()
        x = F.interpolate(x, size=self.input_size, mode="bilinear", align_corners=False)
        x = x.view(b, t, 3, *self.input_size).permute(0, 2, 1, 3, 4)  # (B, 3, T, H, W)
        x = F.gelu(self.proj(x * 2.0 - 1.0))  # (B, D, Tt, Ht, Wt)
        return self.out(x.permute(0, 2, 3, 4, 1))  # (B, Tt, Ht, Wt, D)


class VJEPA2Teacher(nn.Module):
    """A frozen ``transformers.VJEPA2Model`` encoder (no predictor) behind :class:`VideoTeacher`."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        config: Any = model.config
        self.model = model
        self.tubelet = int(config.tubelet_size)
        self.patch = int(config.patch_size)
        self.crop = int(config.crop_size)
        self.dim = int(config.hidden_size)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 1, 3, 1, 1))
        self.requires_grad_(False)
        self.eval()

    @torch.no_grad()
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        b, t = video.shape[:2]
        t = t - t % self.tubelet
        x = video[:, :t].flatten(0, 1).float()
        # V-JEPA 2's RoPE grid is square (crop_size / patch_size): resize; coordinates are
        # normalised, so the aspect change does not move token centres.
        x = F.interpolate(x, size=(self.crop, self.crop), mode="bilinear", align_corners=False)
        x = (x.view(b, t, 3, self.crop, self.crop) - self.mean) / self.std
        tokens = self.model(pixel_values_videos=x, skip_predictor=True).last_hidden_state
        g = self.crop // self.patch
        return tokens.view(b, t // self.tubelet, g, g, self.dim)


def load_vjepa2_teacher(folder: str | Path) -> VJEPA2Teacher:
    """Load a V-JEPA 2 encoder from a local Hugging Face folder (config.json + safetensors)."""
    from transformers import VJEPA2Model

    path = Path(folder)
    if not (path / "config.json").is_file():
        raise TrainingConfigError(
            f"V-JEPA 2 teacher folder {path} has no config.json; expected a local Hugging Face "
            "folder such as one saved by VJEPA2Model.save_pretrained (nothing is downloaded)"
        )
    model = VJEPA2Model.from_pretrained(str(path), local_files_only=True)
    return VJEPA2Teacher(model)


# 2. Token selection and interpolation -------------------------------------------------------------


def teacher_mask(mask: torch.Tensor, grid: tuple[int, int, int], tubelet: int,
                 threshold: float) -> torch.Tensor:
    """Pixel mask of the teacher's frames ``(B, T, H, W)`` -> inside tokens ``(B, Tt, Ht, Wt)``."""
    tt, ht, wt = grid
    b = mask.shape[0]
    m = mask[:, : tt * tubelet].float()
    m = F.adaptive_avg_pool2d(m, (ht, wt)).view(b, tt, tubelet, ht, wt).mean(dim=2)
    return m > threshold


def stratified_select(inside: torch.Tensor, max_tokens: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """Indices ``(M, 3)`` (t, y, x) of at most ``max_tokens`` True cells of ``inside (Tt, Ht, Wt)``.

    Temporal stratification: the budget is shared evenly among the teacher frames that hold
    masked tokens (a frame with fewer tokens than its share gives the rest to the others), and
    each frame's share is a uniform random subset of its tokens.
    """
    per_frame = [torch.nonzero(inside[k]) for k in range(inside.shape[0])]
    counts = {k: len(idx) for k, idx in enumerate(per_frame) if len(idx)}
    quota: dict[int, int] = {}
    budget = max_tokens
    for k in sorted(counts, key=lambda j: counts[j]):  # water-filling, smallest frames first
        share = budget // (len(counts) - len(quota))
        quota[k] = min(counts[k], share)
        budget -= quota[k]
    # Hand what integer division left over to the frames that still have tokens.
    for k in sorted(counts):
        if budget == 0:
            break
        if quota[k] < counts[k]:
            quota[k] += 1
            budget -= 1
    picked = []
    for k, q in sorted(quota.items()):
        idx = per_frame[k]
        where = generator.device if generator is not None else torch.device("cpu")
        order = torch.randperm(len(idx), generator=generator, device=where)[:q]
        yx = idx[order.to(idx.device)]
        picked.append(torch.cat([torch.full_like(yx[:, :1], k), yx], dim=1))
    if not picked:
        return torch.zeros(0, 3, dtype=torch.long, device=inside.device)
    return torch.cat(picked, dim=0)


def latent_frame_centres(num_latent: int, temporal_stride: int) -> torch.Tensor:
    """Pixel-frame time of each latent frame's centre: 0, then ``stride n - (stride - 1) / 2``."""
    n = torch.arange(num_latent, dtype=torch.float32)
    centres = temporal_stride * n - (temporal_stride - 1) / 2.0
    centres[0] = 0.0
    return centres


def interpolate_tokens(hidden: torch.Tensor, coords: torch.Tensor, *, temporal_stride: int
                       ) -> torch.Tensor:
    """Sample ``hidden (F, Hq, Wq, D)`` at ``coords (M, 3)`` = (pixel-frame time, y, x in [0, 1]).

    Trilinear: linear in time between latent-frame centres, bilinear between token centres.
    """
    f, hq, wq, d = hidden.shape
    centres = latent_frame_centres(f, temporal_stride).to(coords.device)
    t = coords[:, 0].clamp(float(centres[0]), float(centres[-1]))
    hi = torch.searchsorted(centres, t.contiguous(), right=False).clamp(1, max(f - 1, 1))
    lo = hi - 1
    t_idx = torch.zeros_like(t) if f == 1 else lo.float() + (t - centres[lo]) / (centres[hi] - centres[lo])
    y_idx = coords[:, 1] * hq - 0.5
    x_idx = coords[:, 2] * wq - 0.5

    def norm(idx: torch.Tensor, size: int) -> torch.Tensor:
        return idx * 0.0 if size == 1 else 2.0 * idx / (size - 1) - 1.0

    grid = torch.stack([norm(x_idx, wq), norm(y_idx, hq), norm(t_idx, f)], dim=-1)
    grid = grid.to(hidden.dtype).view(1, 1, 1, -1, 3)
    volume = hidden.permute(3, 0, 1, 2).unsqueeze(0)  # (1, D, F, Hq, Wq)
    out = F.grid_sample(volume, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.view(d, -1).t()  # (M, D)


def gram_l1(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """Eq. 8 on normalised rows: ``||S S^T - Q Q^T||_1 / M^2``."""
    s = F.normalize(student.float(), dim=-1)
    q = F.normalize(teacher.float(), dim=-1)
    m = s.shape[0]
    return (s @ s.t() - q @ q.t()).abs().sum() / float(m * m)


def hidden_gradient_scale(step: int, config: JepaConfig) -> float:
    """0 during the projector-only warm-up, then linear to 1 over ``open_steps``."""
    if step < config.warmup_steps:
        return 0.0
    if config.open_steps == 0:
        return 1.0
    return min(1.0, (step - config.warmup_steps) / config.open_steps)


# 3. The alignment module --------------------------------------------------------------------------


class JepaAlignment(nn.Module):
    """The trainable projector and eq. 8-9 on a batch; the teacher is held but never trained."""

    def __init__(self, config: JepaConfig, *, hidden_dim: int, teacher: VideoTeacher) -> None:
        super().__init__()
        self.config = config
        self.projector = nn.Sequential(
            nn.Linear(hidden_dim, config.projector_hidden), nn.SiLU(),
            nn.Linear(config.projector_hidden, teacher.dim),
        )
        # Kept out of the module tree: the teacher is frozen and never saved with the projector.
        self._teacher = [teacher]

    @property
    def teacher(self) -> VideoTeacher:
        return self._teacher[0]

    @torch.no_grad()
    def teacher_targets(self, video: torch.Tensor, mask: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """The frozen teacher's tokens of the T future frames and which lie inside the mask.

        video ``(B, T + 1, 3, H, W)`` in [0, 1], mask ``(B, T + 1, H, W)`` ->
        tokens ``(B, Tt, Ht, Wt, Dt)`` and inside ``(B, Tt, Ht, Wt)`` bool. Both depend on the
        clip only, so the trainer computes them once and caches them with the latents.
        """
        if video.ndim != 5 or mask.ndim != 4:
            raise TrainingInputError(
                f"video {tuple(video.shape)}, mask {tuple(mask.shape)}: expected "
                "(B, T + 1, 3, H, W) and (B, T + 1, H, W)"
            )
        tokens = self.teacher.encode(video[:, 1:])
        inside = teacher_mask(mask[:, 1:], tuple(tokens.shape[1:4]),  # type: ignore[arg-type]
                              self.teacher.tubelet, self.config.mask_threshold)
        return tokens, inside

    def forward(
        self, hidden: torch.Tensor, tokens: torch.Tensor, inside: torch.Tensor,
        sigma: torch.Tensor, *, step: int, temporal_stride: int = 4,
        has_mask: torch.Tensor | None = None, generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """L_JEPA of eq. 9 and diagnostics.

        hidden ``(B, F, Hq, Wq, D)``: the model's hidden tokens on the latent token grid;
        tokens, inside: from :meth:`teacher_targets`; sigma ``(B,)``: each sample's noise level.
        """
        if hidden.ndim != 5 or tokens.ndim != 5 or inside.shape != tokens.shape[:4]:
            raise TrainingInputError(
                f"hidden {tuple(hidden.shape)}, tokens {tuple(tokens.shape)}, inside "
                f"{tuple(inside.shape)}: expected (B, F, Hq, Wq, D), (B, Tt, Ht, Wt, Dt) and "
                "(B, Tt, Ht, Wt)"
            )
        cfg = self.config
        a = hidden_gradient_scale(step, cfg)
        hidden = hidden.detach() if a == 0.0 else a * hidden + (1.0 - a) * hidden.detach()
        b, _tt, ht, wt, _ = tokens.shape
        tub = self.teacher.tubelet
        losses, gates, counts = [], [], []
        for i in range(b):
            if has_mask is not None and not bool(has_mask[i]):
                idx = torch.zeros(0, 3, dtype=torch.long, device=tokens.device)
            else:
                idx = stratified_select(inside[i], cfg.max_tokens, generator)
            m_b = int(idx.shape[0])
            counts.append(m_b)
            gate = m_b >= cfg.min_tokens and float(sigma[i]) <= cfg.sigma_max
            gates.append(gate)
            if not gate:
                continue
            q = tokens[i, idx[:, 0], idx[:, 1], idx[:, 2]]  # (M, Dt)
            # Teacher token centres: future frame 1 + tub k + (tub - 1) / 2, normalised y, x.
            t_pix = 1.0 + tub * idx[:, 0].float() + (tub - 1) / 2.0
            coords = torch.stack(
                [t_pix, (idx[:, 1].float() + 0.5) / ht, (idx[:, 2].float() + 0.5) / wt], dim=-1
            ).to(hidden.device)
            h = interpolate_tokens(hidden[i], coords, temporal_stride=temporal_stride)
            losses.append(gram_l1(self.projector(h), q.to(h.device)))
        n_open = sum(gates)
        if losses:
            loss = torch.stack(losses).sum() / max(1, n_open)
        else:
            # Keep every parameter in the graph (DDP needs the same graph on every rank).
            loss = sum((p.sum() * 0.0 for p in self.projector.parameters()),
                       hidden.sum() * 0.0)
        stats = {"jepa_gated_in": float(n_open), "jepa_tokens": float(sum(counts)) / max(1, b),
                 "jepa_grad_scale": a}
        return loss, stats
