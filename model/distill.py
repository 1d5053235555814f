"""Few-step post-training: DMD2 distillation of the teacher into an N-step student (section 3.5).

Players (all receive the same conditions y = (x0, a_1:T, c)):
- the student G (initialised from the teacher), which runs the fixed N-step schedule;
- the frozen teacher, the *real score*;
- the online *fake score* (initialised from the teacher), trained with flow matching on the
  student's detached outputs so that it tracks the student's distribution;
- a GAN classification head on the features of one of the fake score's blocks (eq. 11).

Generator step (eq. 10, 12): backward simulation draws a step k of the fixed schedule, runs the
student's earlier steps without gradient from pure noise, and takes the student's clean
prediction z~0 at step k with gradient. z~0 is noised at a DMD level tau; the DMD gradient is
``(x0_fake - x0_real) / mean|z~0 - x0_real|`` (the DMD2 / Cosmos-Predict2.5 normaliser; the
alternative ``mean|x0_fake - x0_real|`` is ``normaliser="gradient"``), applied through the
surrogate ``0.5 * ||z~0 - stop_grad(z~0 - grad)||^2``. The adversarial term
``-log D(z_u^f)`` = ``softplus(-logit)`` is added with weight lambda_adv.

Fake-score step (two time-scales: ``fake_updates_per_generator`` of these per generator step):
flow matching on noised detached student outputs, plus the discriminator loss
``-log D(z_u^r) - log(1 - D(z_u^f))`` = ``softplus(-l_r) + softplus(l_f)`` (eq. 11).

Two choices the paper leaves open, made here: the GAN head reads the output of the fake score's
last block by default (``gan_block``; the paper names "bottleneck features", which a plain
transformer stack does not single out, so any block may be chosen), and the GAN noise level u is
drawn as the DMD level tau in the generator step (shifted U(dmd_sigma_low, dmd_sigma_high)) but
as the fake score's flow-matching sigma in the discriminator step (shifted U(0, 1)), so that the
discriminator's real and fake inputs share the noise the fake score is trained at.

The velocity networks are any ``nn.Module`` called as ``net(latents (B, C, F, H, W), sigma (B,),
cond) -> velocity`` that keeps latent frame 0 as clean conditioning (TI2V: its tokens see
timestep 0). The GAN head reads the output of one block, captured with a forward hook, so the
networks need no extra output.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from model.losses import add_noise, shift_sigma
from model.train_errors import TrainingConfigError, TrainingInputError

__all__ = [
    "DMD2",
    "DistillConfig",
    "GanHead",
    "capture_output",
    "euler_sample",
    "student_sigmas",
]


@dataclass(frozen=True, kw_only=True, slots=True)
class DistillConfig:
    """Hyper-parameters of DMD2 distillation (section 3.5)."""

    student_timesteps: tuple[float, ...] = (1000.0, 750.0, 500.0, 250.0)
    """The fixed N-step schedule, before the shift (the published Wan 4-step recipe)."""
    shift: float = 5.0
    """Wan timestep shift applied to the schedule and to the DMD / GAN noise levels."""
    dmd_sigma_low: float = 0.02
    """Lower end of the DMD noise level tau (uniform, then shifted)."""
    dmd_sigma_high: float = 0.98
    """Upper end of tau."""
    normaliser: Literal["real_residual", "gradient"] = "real_residual"
    """DMD gradient normaliser: mean|z~0 - x0_real| (DMD2) or mean|x0_fake - x0_real|."""
    fake_updates_per_generator: int = 5
    """Two-time-scale update rule: fake-score steps per generator step."""
    lambda_adv: float = 0.01
    """Weight of the generator's adversarial loss (eq. 12); 0 turns the GAN off."""
    lambda_disc: float = 1.0
    """Weight of the discriminator loss (eq. 11) in the fake-score step."""
    gan_block: int = -1
    """Fake-score block whose output feeds the classification head (negative: from the end)."""
    real_guidance: float = 1.0
    """Guidance of the real score, ``v_u + g (v - v_u)`` (1: none; > 1 needs unconditional
    conditions: the trainer passes the action-blind ones, so the student is distilled towards
    a real score that follows the plan more strongly)."""

    def __post_init__(self) -> None:
        ts = self.student_timesteps
        if not ts or any(not 0 < t <= 1000 for t in ts) or list(ts) != sorted(ts, reverse=True):
            raise TrainingConfigError(
                f"DistillConfig.student_timesteps = {ts}; expected a strictly decreasing "
                "non-empty tuple in (0, 1000]"
            )
        if len(set(ts)) != len(ts):
            raise TrainingConfigError(f"DistillConfig.student_timesteps = {ts} repeats a step")
        if any(float(t) != int(t) for t in ts):
            raise TrainingConfigError(
                f"DistillConfig.student_timesteps = {ts}; expected whole timesteps (the exported "
                "student's sampler stores them as integers)")
        checks = (
            ("shift", self.shift > 0, "> 0"),
            ("dmd_sigma_low", 0 <= self.dmd_sigma_low < self.dmd_sigma_high, "< dmd_sigma_high"),
            ("dmd_sigma_high", self.dmd_sigma_high <= 1, "<= 1"),
            ("normaliser", self.normaliser in ("real_residual", "gradient"),
             "'real_residual' or 'gradient'"),
            ("fake_updates_per_generator", self.fake_updates_per_generator >= 1, ">= 1"),
            ("lambda_adv", self.lambda_adv >= 0, ">= 0"),
            ("lambda_disc", self.lambda_disc >= 0, ">= 0"),
            ("real_guidance", self.real_guidance >= 1, ">= 1"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise TrainingConfigError(
                    f"DistillConfig.{name} = {getattr(self, name)!r}; expected {expected}"
                )


def _randn(shape: Sequence[int], generator: torch.Generator | None,
           device: torch.device) -> torch.Tensor:
    """Normal noise drawn on the generator's device (a CPU generator cannot draw on CUDA), then
    moved to ``device``."""
    where = generator.device if generator is not None else device
    return torch.randn(tuple(shape), generator=generator, device=where).to(device)


def _rand(n: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    """Uniform [0, 1) draws, as :func:`_randn`."""
    where = generator.device if generator is not None else device
    return torch.rand(n, generator=generator, device=where).to(device)


def _randint(n: int, generator: torch.Generator | None) -> int:
    """A uniform draw from ``0 .. n - 1`` on the generator's device (the CPU without one)."""
    where = generator.device if generator is not None else torch.device("cpu")
    return int(torch.randint(n, (1,), generator=generator, device=where).item())


def student_sigmas(config: DistillConfig) -> torch.Tensor:
    """The student's N noise levels: ``shift(t / 1000)`` for the fixed schedule."""
    t = torch.tensor(config.student_timesteps, dtype=torch.float32) / 1000.0
    return shift_sigma(t, config.shift)


@contextmanager
def capture_output(module: nn.Module) -> Iterator[list[torch.Tensor]]:
    """Collect ``module``'s outputs (the first element if it returns a tuple) while inside."""
    seen: list[torch.Tensor] = []

    def hook(_m: nn.Module, _i: Any, out: Any) -> None:
        seen.append(out[0] if isinstance(out, tuple) else out)

    handle = module.register_forward_hook(hook)
    try:
        yield seen
    finally:
        handle.remove()


class GanHead(nn.Module):
    """Classification head on fake-score features ``(B, N, D)`` or ``(B, D, ...)``: one logit."""

    def __init__(self, feature_dim: int, hidden: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(feature_dim), nn.Linear(feature_dim, hidden), nn.SiLU(),
            nn.Linear(hidden, 1),
        )
        self.feature_dim = feature_dim

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.ndim == 3 and features.shape[-1] == self.feature_dim:  # (B, N, D) tokens
            pooled = features.mean(dim=1)
        elif features.ndim >= 3 and features.shape[1] == self.feature_dim:  # (B, D, ...) maps
            pooled = features.flatten(2).mean(dim=2)
        else:
            raise TrainingInputError(
                f"GAN features {tuple(features.shape)}: expected (B, N, {self.feature_dim}) tokens "
                f"or (B, {self.feature_dim}, ...) maps"
            )
        return self.net(pooled.float()).squeeze(-1)


def _with_first(x: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """Put the clean conditioning latent frame ``first (B, C, 1, H, W)`` in place of frame 0."""
    return torch.cat([first, x[:, :, 1:]], dim=2)


def _x0_from_velocity(xt: torch.Tensor, v: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    return xt - sigma.view(-1, 1, 1, 1, 1).to(xt.dtype) * v


@torch.no_grad()
def euler_sample(
    net: nn.Module, noise: torch.Tensor, first: torch.Tensor, cond: Any, *, steps: int,
    shift: float,
) -> torch.Tensor:
    """The teacher's multi-step Euler flow sampler (reference for the student; eval)."""
    sigmas = shift_sigma(torch.linspace(1.0, 0.0, steps + 1), shift).to(noise.device)
    x = _with_first(noise, first)
    b = noise.shape[0]
    for i in range(steps):
        s, s_next = sigmas[i], sigmas[i + 1]
        v = net(x, s.expand(b), cond)
        x = _with_first(x + (s_next - s) * v, first)
    return x


class DMD2(nn.Module):
    """Student, fake score and GAN head; the frozen real score is held outside the module tree."""

    def __init__(self, teacher: nn.Module, config: DistillConfig, *, feature_dim: int,
                 gan_blocks: nn.ModuleList | None = None) -> None:
        super().__init__()
        self.config = config
        self.student = copy.deepcopy(teacher)
        self.fake_score = copy.deepcopy(teacher)
        self.gan_head = GanHead(feature_dim)
        real = copy.deepcopy(teacher).requires_grad_(False).eval()
        self._real = [real]  # frozen, not saved with the distillation state
        blocks = gan_blocks if gan_blocks is not None else getattr(self.fake_score, "blocks", None)
        if not isinstance(blocks, nn.ModuleList) or not len(blocks):
            raise TrainingConfigError(
                "DMD2 needs the fake score's transformer blocks (a `blocks` ModuleList) to read "
                "the GAN head's features"
            )
        if not -len(blocks) <= config.gan_block < len(blocks):
            raise TrainingConfigError(
                f"DistillConfig.gan_block = {config.gan_block}; the fake score has {len(blocks)} "
                f"blocks, so expected {-len(blocks)} to {len(blocks) - 1}")
        self._gan_block_index = config.gan_block % len(blocks)
        self.register_buffer("sigmas", student_sigmas(config), persistent=False)

    sigmas: torch.Tensor

    @property
    def real_score(self) -> nn.Module:
        return self._real[0]

    def _fake_block(self) -> nn.Module:
        blocks = self.fake_score.blocks
        if not isinstance(blocks, nn.ModuleList):
            raise TrainingConfigError("the fake score's `blocks` is not a ModuleList")
        return blocks[self._gan_block_index]

    # 1. Student rollouts --------------------------------------------------------------------------

    def student_step(self, x: torch.Tensor, k: int, cond: Any) -> torch.Tensor:
        """The student's clean prediction z~0 from ``x`` at schedule step ``k``."""
        sigma = self.sigmas[k].expand(x.shape[0])
        return _x0_from_velocity(x, self.student(x, sigma, cond), sigma)

    def simulate(self, first: torch.Tensor, cond: Any, *, shape: torch.Size, grad_step: int,
                 generator: torch.Generator | None = None) -> torch.Tensor:
        """Backward simulation: student steps ``0 .. grad_step - 1`` without gradient, then
        ``grad_step`` with gradient (if grad is enabled); returns z~0 with frame 0 = ``first``.

        Between steps the clean prediction is re-noised with fresh noise to the next level
        (the same rule as the few-step sampler at inference).
        """
        device = first.device
        x = _with_first(_randn(shape, generator, device), first)
        with torch.no_grad():
            for k in range(grad_step):
                x0 = _with_first(self.student_step(x, k, cond), first)
                eps = _randn(shape, generator, device)
                x = add_noise(x0, eps, self.sigmas[k + 1].expand(shape[0]))
        return _with_first(self.student_step(x, grad_step, cond), first)

    @torch.no_grad()
    def sample(self, first: torch.Tensor, cond: Any, *, shape: torch.Size,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """The full N-step student rollout (inference rule)."""
        return self.simulate(first, cond, shape=shape, grad_step=len(self.sigmas) - 1,
                             generator=generator)

    def _draw(self, n: int, low: float, high: float, generator: torch.Generator | None,
              device: torch.device) -> torch.Tensor:
        u = low + (high - low) * _rand(n, generator, device)
        return shift_sigma(u, self.config.shift)

    def _real_velocity(self, x: torch.Tensor, sigma: torch.Tensor, cond: Any,
                       uncond: Any) -> torch.Tensor:
        v = self.real_score(x, sigma, cond)
        g = self.config.real_guidance
        if g != 1.0:
            if uncond is None:
                raise TrainingInputError(
                    f"real_guidance = {g} needs unconditional conditions (uncond); got None"
                )
            v_u = self.real_score(x, sigma, uncond)
            v = v_u + g * (v - v_u)
        return v

    def _logits(self, x: torch.Tensor, sigma: torch.Tensor, cond: Any) -> tuple[torch.Tensor,
                                                                              torch.Tensor]:
        """Fake-score velocity and the GAN head's logit on its intermediate features."""
        with capture_output(self._fake_block()) as seen:
            v = self.fake_score(x, sigma, cond)
        return v, self.gan_head(seen[-1])

    # 2. Losses ------------------------------------------------------------------------------------

    def generator_loss(self, real: torch.Tensor, cond: Any, *, uncond: Any = None,
                       generator: torch.Generator | None = None) -> tuple[torch.Tensor,
                                                                          dict[str, float]]:
        """eq. 12: L_DMD + lambda_adv L_adv^G for a batch of real latents ``(B, C, F, H, W)``.

        Only the student receives gradients (fake score and head are frozen for this step).
        """
        cfg = self.config
        b, device = real.shape[0], real.device
        first = real[:, :, :1]
        k = _randint(len(self.sigmas), generator)
        self.fake_score.requires_grad_(False)
        self.gan_head.requires_grad_(False)
        try:
            z0 = self.simulate(first, cond, shape=real.shape, grad_step=k, generator=generator)
            tau = self._draw(b, cfg.dmd_sigma_low, cfg.dmd_sigma_high, generator, device)
            eps = _randn(real.shape, generator, device)
            with torch.no_grad():
                zt = add_noise(z0.detach(), eps, tau)
                x0_real = _x0_from_velocity(zt, self._real_velocity(zt, tau, cond, uncond), tau)
                x0_fake = _x0_from_velocity(zt, self.fake_score(zt, tau, cond), tau)
                diff = (x0_fake - x0_real)[:, :, 1:]
                ref = diff if cfg.normaliser == "gradient" else (z0.detach() - x0_real)[:, :, 1:]
                norm = ref.abs().flatten(1).mean(dim=1).clamp_min(1e-6).view(-1, 1, 1, 1, 1)
                grad = torch.nan_to_num(diff / norm)
            future = z0[:, :, 1:]
            dmd = 0.5 * F.mse_loss(future.float(), (future - grad).detach().float())
            loss = dmd
            stats = {"dmd": float(dmd.detach()), "dmd_gap": float(diff.abs().mean()),
                     "sim_step": float(k)}
            if cfg.lambda_adv > 0:
                u = self._draw(b, cfg.dmd_sigma_low, cfg.dmd_sigma_high, generator, device)
                eps_u = _randn(real.shape, generator, device)
                _, logit = self._logits(add_noise(z0, eps_u, u), u, cond)
                adv = F.softplus(-logit).mean()  # -log D(z_u^f)
                loss = loss + cfg.lambda_adv * adv
                stats["adv_g"] = float(adv.detach())
        finally:
            self.fake_score.requires_grad_(True)
            self.gan_head.requires_grad_(True)
        return loss, stats

    def fake_score_loss(self, real: torch.Tensor, cond: Any, *,
                        generator: torch.Generator | None = None) -> tuple[torch.Tensor,
                                                                           dict[str, float]]:
        """Flow matching of the fake score on detached student outputs + the GAN head's eq. 11.

        The noised fake sample of the flow-matching term doubles as z_u^f (u = its noise level).
        """
        b, device = real.shape[0], real.device
        first = real[:, :, :1]
        k = _randint(len(self.sigmas), generator)
        with torch.no_grad():
            z0 = self.simulate(first, cond, shape=real.shape, grad_step=k, generator=generator)
        sigma = self._draw(b, 0.0, 1.0, generator, device)
        eps = _randn(real.shape, generator, device)
        zt = add_noise(z0, eps, sigma)
        v, logit_fake = self._logits(zt, sigma, cond)
        fm = F.mse_loss(v[:, :, 1:].float(), (eps - z0)[:, :, 1:].float())
        loss = fm
        stats = {"fake_fm": float(fm.detach())}
        if self.config.lambda_adv > 0:
            eps_r = _randn(real.shape, generator, device)
            _, logit_real = self._logits(add_noise(real, eps_r, sigma), sigma, cond)
            # -log D(z^r) - log(1 - D(z^f)), D = sigmoid(logit)
            disc = F.softplus(-logit_real).mean() + F.softplus(logit_fake).mean()
            loss = loss + self.config.lambda_disc * disc
            stats["adv_d"] = float(disc.detach())
        return loss, stats
