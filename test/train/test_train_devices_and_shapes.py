"""Training paths under a generator on another device, bfloat16 latents and mis-shaped flags.

PyTorch refuses a random draw whose device differs from its generator's ("Expected a 'cuda'
device type for generator"); this CPU build has no CUDA generator, so `strict_draws` makes the
CPU functions apply the same rule, and `_Elsewhere` stands for a generator on a CUDA device
(it draws with a CPU generator underneath, so the values stay checkable).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import pytest
import torch
from torch import nn

from model.config import VAEConfig, preset
from model.distill import DMD2, DistillConfig
from model.jepa import stratified_select
from model.losses import (
    FlowMatchingConfig,
    depth_latent_loss,
    object_token_weights,
    sample_sigmas,
    shift_sigma,
)
from model.train_errors import TrainingInputError
from model.trainer import TeacherObjective, TrainConfig, VelocityNet
from model.transformer import DreamXTransformer, TransformerOutput

pytestmark = pytest.mark.usefixtures("one_thread")


class _Elsewhere:
    """A generator that reports a CUDA device and draws with a seeded CPU generator."""

    def __init__(self, seed: int) -> None:
        self.device = torch.device("cuda")
        self.cpu = torch.Generator().manual_seed(seed)


@pytest.fixture
def strict_draws(monkeypatch: pytest.MonkeyPatch) -> None:
    """torch.rand / randn / randint / randperm refuse a device other than their generator's."""

    def strict(real: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
        def draw(*args: Any, generator: Any = None, device: Any = None, **kwargs: Any
                 ) -> torch.Tensor:
            if generator is None:
                return real(*args, device=device, **kwargs)
            asked = torch.device(device if device is not None else "cpu")
            if asked.type != generator.device.type:
                raise RuntimeError(f"Expected a '{asked.type}' device type for generator but "
                                   f"found '{generator.device.type}'")
            if isinstance(generator, _Elsewhere):
                return real(*args, generator=generator.cpu, **kwargs)  # on the CPU
            return real(*args, generator=generator, device=device, **kwargs)
        return draw

    for name in ("rand", "randn", "randint", "randperm"):
        monkeypatch.setattr(torch, name, strict(getattr(torch, name)))


def test_sample_sigmas_draws_on_the_generators_device_and_moves_them(strict_draws: None) -> None:
    cfg = FlowMatchingConfig()
    # A seeded CPU generator with another target device (here "meta", as "cuda" would be).
    moved = sample_sigmas(3, cfg, generator=torch.Generator().manual_seed(0), device="meta")
    assert moved.device.type == "meta"
    assert moved.shape == (3,)
    here = sample_sigmas(3, cfg, generator=torch.Generator().manual_seed(0))
    expected = shift_sigma(torch.rand(3, generator=torch.Generator().manual_seed(0)), cfg.shift)
    assert torch.equal(here, expected)  # the CPU draw is unchanged


class _X0Net(nn.Module):
    """v = (x - P) / sigma: a denoiser that predicts P, with one block for the GAN head."""

    def __init__(self, p: torch.Tensor) -> None:
        super().__init__()
        self.p = nn.Parameter(p.clone())
        self.blocks = nn.ModuleList([nn.Identity()])

    def forward(self, x: torch.Tensor, sigma: torch.Tensor, cond: Any = None) -> torch.Tensor:
        return self.blocks[0](x - self.p) / sigma.view(-1, 1, 1, 1, 1)


def test_dmd2_losses_accept_a_generator_on_another_device(strict_draws: None) -> None:
    shape = (1, 2, 3, 2, 2)
    net = _X0Net(torch.zeros(shape))
    dmd = DMD2(net, DistillConfig(lambda_adv=0.1), feature_dim=2)
    real = torch.ones(shape)
    loss_g, stats = dmd.generator_loss(real, None, generator=_Elsewhere(0))  # type: ignore[arg-type]
    loss_f, _ = dmd.fake_score_loss(real, None, generator=_Elsewhere(1))  # type: ignore[arg-type]
    assert torch.isfinite(loss_g)
    assert torch.isfinite(loss_f)
    assert 0 <= stats["sim_step"] < len(dmd.sigmas)


def test_stratified_select_accepts_a_generator_on_another_device(strict_draws: None) -> None:
    inside = torch.zeros(2, 3, 3, dtype=torch.bool)
    inside[0, :2] = True
    inside[1, 1] = True
    idx = stratified_select(inside, 4, _Elsewhere(0))  # type: ignore[arg-type]
    assert idx.shape == (4, 3)
    assert all(inside[t, y, x] for t, y, x in idx.tolist())
    # The same draws as the CPU generator it stands for.
    assert torch.equal(idx, stratified_select(inside, 4, torch.Generator().manual_seed(0)))


class _Recorder(nn.Module):
    """A transformer stand-in that records the timesteps it is given."""

    patch_size = (1, 1, 1)

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[torch.Tensor] = []

    def forward(self, latents: torch.Tensor, timestep: torch.Tensor, *args: Any, **kwargs: Any
                ) -> TransformerOutput:
        self.seen.append(timestep)
        return TransformerOutput(sample=latents)


def test_velocity_net_keeps_float32_timesteps_for_bfloat16_latents() -> None:
    recorder = _Recorder()
    net = VelocityNet(recorder)  # type: ignore[arg-type]
    latents = torch.zeros(1, 2, 2, 1, 1, dtype=torch.bfloat16)
    net(latents, torch.tensor([0.9375]), {"text": torch.zeros(1, 1, 1)})
    t = recorder.seen[-1]
    assert t.dtype == torch.float32
    assert t.tolist() == [[0.0, 937.5]]  # bfloat16 would have made it 936


class _StrideSpy(nn.Module):
    """A V-JEPA alignment stand-in that records the temporal stride it is given."""

    def __init__(self) -> None:
        super().__init__()
        self.strides: list[int] = []

    def forward(self, hidden: torch.Tensor, *args: Any, temporal_stride: int = 4, **kwargs: Any
                ) -> tuple[torch.Tensor, dict[str, float]]:
        self.strides.append(temporal_stride)
        return hidden.sum() * 0.0, {"jepa_gated_in": 0.0}


def test_teacher_objective_gives_the_jepa_alignment_the_vaes_temporal_factor() -> None:
    base = preset("tiny")
    vae = dataclasses.replace(base.vae, temperal_downsample=(False, True),
                              scale_factor_temporal=2)
    assert isinstance(vae, VAEConfig)
    config = dataclasses.replace(base, vae=vae, depth=dataclasses.replace(base.depth,
                                                                           num_blocks=0))
    torch.manual_seed(0)
    spy = _StrideSpy()
    objective = TeacherObjective(VelocityNet(DreamXTransformer(config)), TrainConfig(stage="teacher"),
                                 spy, has_depth_branch=False)  # type: ignore[arg-type]
    b, f = 1, config.latent_frames(5)  # 5 frames -> 3 latent frames at a factor of 2
    h, w = config.latent_size
    grid = (f, h // 2, w // 2)
    eye = torch.eye(4).expand(b, 2, f, 4, 4)
    batch = {
        "latents": torch.randn(b, config.vae.z_dim, f, h, w),
        "text": torch.randn(b, config.text.max_tokens, config.text.dim),
        "A": eye, "A_inv": eye, "g": torch.zeros(b, 2, f),
        "mask_tokens": torch.zeros(b, *grid), "has_mask": torch.tensor([False]),
        "jepa_tokens": torch.zeros(b, 1, 1, 1, 1), "jepa_inside": torch.zeros(b, 1, 1, 1),
    }
    objective(batch, step=0, seed=0, rank=0)
    assert spy.strides == [2]


def test_flags_of_the_wrong_shape_are_refused_not_broadcast() -> None:
    pred, target = torch.zeros(2, 2, 1, 2, 2), torch.ones(2, 2, 1, 2, 2)
    # A (2, 1) flag would have broadcast against the two losses into a 2 x 2 sum.
    with pytest.raises(TrainingInputError, match=r"has_depth has shape \(2, 1\); expected \(2,\)"):
        depth_latent_loss(pred, target, torch.tensor([[True], [False]]))
    valid = torch.ones(2, 1, 2, 2, dtype=torch.bool)
    with pytest.raises(TrainingInputError, match=r"has_mask has shape \(1,\); expected \(2,\)"):
        object_token_weights(torch.zeros(2, 1, 2, 2), valid, lambda_mask=3.0,
                             has_mask=torch.tensor([True]))
