"""Flow-matching samplers: the multi-step teacher and the fixed-schedule few-step student.

Convention (Wan's rectified flow): x_sigma = (1 - sigma) x_0 + sigma eps, the network predicts the
velocity v = eps - x_0 at timestep t = sigma * num_train_timesteps, so x_0 = x_sigma - sigma v.
The timestep shift maps u in [0, 1] to sigma = s u / (1 + (s - 1) u) (more time at high noise).

TI2V conditioning: the first latent frame is the clean observation latent. Before every network
call it is written into x and its tokens get timestep 0 (the denoiser closure does the latter);
after every update it is written back, so the returned latents start with the observation.

- `sample_teacher`: N Euler steps on the shifted uniform grid sigma(1), ..., sigma(1/N), 0.
- `sample_student`: the DMD2 few-step schedule (paper, section 3.5; default t = 1000, 750, 500,
  250 with shift 5, i.e. sigma = 1, 0.9375, 0.8333, 0.625): at each step the network's clean
  estimate x_0 = x - sigma v is re-noised to the next sigma with fresh noise; the last estimate is
  returned. Exactly one network call per step.

Batching over candidate plans: all tensors carry the candidate batch; noise is drawn for ONE
candidate from the seeded generator and shared by all (common random numbers), so the K candidates
of `Predictor.predict_many` get the noise that K separate `predict` calls with the same seed get,
and differences between candidates come from their plans alone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

__all__ = [
    "Denoiser",
    "add_noise",
    "clean_from_velocity",
    "sample_student",
    "sample_teacher",
    "shift_sigmas",
    "student_sigmas",
    "teacher_sigmas",
]

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(x (B, C, F, h, w), t (B,) float timesteps) -> velocity (B, C, F, h, w)."""


def shift_sigmas(u: torch.Tensor, shift: float) -> torch.Tensor:
    """sigma = s u / (1 + (s - 1) u)."""
    return shift * u / (1.0 + (shift - 1.0) * u)


def add_noise(x0: torch.Tensor, noise: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """x_sigma = (1 - sigma) x0 + sigma eps; sigma broadcasts from (B,). The velocity target is
    eps - x0 (for TI2V training, keep frame 0 clean and exclude it from the loss)."""
    s = sigma.reshape(-1, *([1] * (x0.ndim - 1))).to(x0)
    return (1.0 - s) * x0 + s * noise


def clean_from_velocity(x: torch.Tensor, velocity: torch.Tensor, sigma: torch.Tensor
                        ) -> torch.Tensor:
    """x0 = x_sigma - sigma v (the clean estimate DMD2 uses)."""
    s = sigma.reshape(-1, *([1] * (x.ndim - 1))).to(x)
    return x - s * velocity


def teacher_sigmas(steps: int, shift: float) -> torch.Tensor:
    """(steps + 1,) float64 sigmas from 1 down to 0 on the shifted uniform grid."""
    u = torch.linspace(1.0, 0.0, steps + 1, dtype=torch.float64)
    return shift_sigmas(u, shift)


def student_sigmas(timesteps: Sequence[int], shift: float, num_train_timesteps: int = 1000
                   ) -> torch.Tensor:
    """(N,) float64 sigmas of the fixed student schedule."""
    u = torch.tensor([float(t) / num_train_timesteps for t in timesteps], dtype=torch.float64)
    return shift_sigmas(u, shift)


def _noise(like: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    # one candidate's noise, shared across the batch (drawn on the CPU: reproducible everywhere)
    one = torch.randn((1, *like.shape[1:]), generator=generator, dtype=torch.float32)
    return one.to(device=like.device, dtype=like.dtype).expand_as(like).clone()


def _condition(x: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    x = x.clone()
    x[:, :, :1] = first
    return x


def sample_teacher(denoise: Denoiser, first_latent: torch.Tensor, shape: Sequence[int], *,
                   steps: int, shift: float, generator: torch.Generator,
                   num_train_timesteps: int = 1000) -> torch.Tensor:
    """N-step Euler flow-matching sampler. Returns clean latents (B, C, F, h, w).

    `first_latent` (B or 1, C, 1, h, w) is the observation latent, `shape` the full latent shape.
    """
    x = _noise(torch.empty(tuple(shape), device=first_latent.device, dtype=first_latent.dtype),
               generator)
    sigmas = teacher_sigmas(steps, shift)
    for i in range(steps):
        sigma, nxt = float(sigmas[i]), float(sigmas[i + 1])
        x = _condition(x, first_latent)
        t = torch.full((x.shape[0],), sigma * num_train_timesteps, device=x.device)
        v = denoise(x, t)
        x = x + (nxt - sigma) * v
    return _condition(x, first_latent)


def sample_student(denoise: Denoiser, first_latent: torch.Tensor, shape: Sequence[int], *,
                   timesteps: Sequence[int], shift: float, generator: torch.Generator,
                   num_train_timesteps: int = 1000) -> torch.Tensor:
    """Few-step DMD2 sampler on a fixed schedule (one network call per timestep)."""
    like = torch.empty(tuple(shape), device=first_latent.device, dtype=first_latent.dtype)
    sigmas = student_sigmas(timesteps, shift, num_train_timesteps)
    x = _noise(like, generator)  # pure noise, also if the schedule starts below sigma = 1
    x0 = x
    for i in range(len(sigmas)):
        sigma = float(sigmas[i])
        x = _condition(x, first_latent)
        t = torch.full((x.shape[0],), sigma * num_train_timesteps, device=x.device)
        x0 = _condition(x - sigma * denoise(x, t), first_latent)
        if i + 1 < len(sigmas):
            nxt = float(sigmas[i + 1])
            x = (1.0 - nxt) * x0 + nxt * _noise(like, generator)
    return x0
