"""DMD2 distillation (seed section 3.5, eq. 10-12): hand references and a tiny distillation run."""

from __future__ import annotations

from typing import Any

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from model.distill import DMD2, DistillConfig, GanHead, euler_sample, student_sigmas
from model.losses import FlowMatchingConfig, add_noise, flow_target, sample_sigmas, shift_sigma
from model.testing import TinyVelocityNet
from model.train_errors import TrainingConfigError, TrainingInputError

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny networks run fastest on one thread


class X0Net(nn.Module):
    """Predicts a fixed clean latent: v = (x - P) / sigma, so x - sigma v = P exactly."""

    def __init__(self, p: torch.Tensor) -> None:
        super().__init__()
        self.p = nn.Parameter(p.clone())
        self.blocks = nn.ModuleList([nn.Identity()])
        self.calls: list[bool] = []

    def forward(self, x: torch.Tensor, sigma: torch.Tensor, cond: Any = None) -> torch.Tensor:
        self.calls.append(torch.is_grad_enabled())
        return (x - self.p) / sigma.view(-1, 1, 1, 1, 1)


def _players(normaliser: str) -> tuple[DMD2, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    p, q, r = (torch.randn(1, 2, 3, 2, 2, generator=g) for _ in range(3))
    cfg = DistillConfig(lambda_adv=0.0, normaliser=normaliser)  # type: ignore[arg-type]
    dmd = DMD2(X0Net(p), cfg, feature_dim=2)
    dmd.fake_score = X0Net(q)
    dmd._real[0] = X0Net(r).requires_grad_(False)
    return dmd, p, q, r


@pytest.mark.parametrize("normaliser", ["real_residual", "gradient"])
def test_dmd_gradient_is_normalised_score_difference(normaliser: str) -> None:
    dmd, p, q, r = _players(normaliser)
    real = torch.randn(1, 2, 3, 2, 2)
    loss, stats = dmd.generator_loss(real, None, generator=torch.Generator().manual_seed(1))
    loss.backward()
    fut = (slice(None), slice(None), slice(1, None))
    diff = (q - r)[fut]
    ref = diff if normaliser == "gradient" else (p - r)[fut]
    expected = diff / ref.abs().mean() / diff.numel()  # d/dz 0.5 mean((z - sg(z - g))^2) = g / n
    grad = dmd.student.p.grad
    assert grad is not None
    assert torch.allclose(grad[fut], expected, atol=1e-6)
    assert torch.all(grad[:, :, 0] == 0)  # the conditioning frame gets no gradient
    assert stats["dmd_gap"] == pytest.approx(diff.abs().mean().item(), rel=1e-5)


def test_backward_simulation_tracks_gradient_only_at_the_sampled_step() -> None:
    dmd, *_ = _players("real_residual")
    student = dmd.student
    assert isinstance(student, X0Net)
    first = torch.zeros(1, 2, 1, 2, 2)
    for k in range(4):
        student.calls.clear()
        z0 = dmd.simulate(first, None, shape=torch.Size((1, 2, 3, 2, 2)), grad_step=k)
        assert student.calls == [False] * k + [True]
        assert z0.requires_grad
        assert torch.equal(z0[:, :, :1], first)


def test_student_schedule_is_the_shifted_four_step_wan_recipe() -> None:
    sig = student_sigmas(DistillConfig())
    expected = shift_sigma(torch.tensor([1.0, 0.75, 0.5, 0.25]), 5.0)
    assert torch.allclose(sig, expected)
    assert sig[0] == 1.0


def _tiny_dmd(lambda_adv: float = 0.01) -> tuple[DMD2, torch.Tensor]:
    torch.manual_seed(0)
    net = TinyVelocityNet(channels=2, grid=(2, 1, 1), width=16)
    dmd = DMD2(net, DistillConfig(lambda_adv=lambda_adv), feature_dim=16)
    return dmd, torch.randn(4, 2, 2, 1, 1)


def _snapshot(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _changed(module: nn.Module, before: list[torch.Tensor]) -> bool:
    return any(not torch.equal(p, b) for p, b in zip(module.parameters(), before, strict=True))


def test_generator_step_updates_only_the_student_and_fake_step_only_fake_and_head() -> None:
    dmd, real = _tiny_dmd()
    opt = torch.optim.SGD(dmd.parameters(), lr=0.1)
    snaps = {n: _snapshot(getattr(dmd, n)) for n in ("student", "fake_score", "gan_head")}
    loss, stats = dmd.generator_loss(real, None, generator=torch.Generator().manual_seed(0))
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert "adv_g" in stats
    assert _changed(dmd.student, snaps["student"])
    assert not _changed(dmd.fake_score, snaps["fake_score"])
    assert not _changed(dmd.gan_head, snaps["gan_head"])
    snaps = {n: _snapshot(getattr(dmd, n)) for n in ("student", "fake_score", "gan_head")}
    loss, stats = dmd.fake_score_loss(real, None, generator=torch.Generator().manual_seed(0))
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert "adv_d" in stats
    assert not _changed(dmd.student, snaps["student"])
    assert _changed(dmd.fake_score, snaps["fake_score"])
    assert _changed(dmd.gan_head, snaps["gan_head"])


def test_discriminator_loss_is_the_non_saturating_eq_11() -> None:
    head = GanHead(4, hidden=8)
    feats = torch.randn(3, 5, 4)
    logit = head(feats)
    d = torch.sigmoid(logit)
    # -log D(real) and -log(1 - D(fake)) written with softplus, as in fake_score_loss
    assert torch.allclose(F.softplus(-logit), -torch.log(d), atol=1e-5)
    assert torch.allclose(F.softplus(logit), -torch.log(1 - d), atol=1e-5)
    assert head(feats.transpose(1, 2)).shape == (3,)  # (B, D, N) maps pool the same way
    assert torch.allclose(head(feats.transpose(1, 2)), logit, atol=1e-6)


def test_config_validation() -> None:
    with pytest.raises(TrainingConfigError, match="strictly decreasing"):
        DistillConfig(student_timesteps=(250.0, 500.0))
    with pytest.raises(TrainingConfigError, match="fake_updates_per_generator = 0"):
        DistillConfig(fake_updates_per_generator=0)
    with pytest.raises(TrainingConfigError, match="expected whole timesteps"):
        DistillConfig(student_timesteps=(1000.0, 937.5))
    p = torch.zeros(1, 2, 3, 2, 2)
    with pytest.raises(TrainingConfigError, match="gan_block = 5; the fake score has 1 blocks"):
        DMD2(X0Net(p), DistillConfig(gan_block=5), feature_dim=2)


def test_the_trainer_refuses_what_it_cannot_honour() -> None:
    import dataclasses

    from model.config import preset
    from model.jepa import JepaConfig
    from model.train_config import TrainConfig
    from model.trainer import _check_model_fits

    tiny = preset("tiny")
    _check_model_fits(tiny, TrainConfig(stage="teacher"))
    with pytest.raises(TrainingConfigError, match="num_train_timesteps = 500"):
        _check_model_fits(tiny, TrainConfig(stage="teacher",
                                            fm=FlowMatchingConfig(num_train_timesteps=500)))
    scaled = dataclasses.replace(tiny, sampler=dataclasses.replace(
        tiny.sampler, num_train_timesteps=500, student_timesteps=(500, 250)))
    with pytest.raises(TrainingConfigError, match="sampler.num_train_timesteps = 500"):
        _check_model_fits(scaled, TrainConfig(stage="teacher"))
    blocks = tiny.transformer.num_layers
    with pytest.raises(TrainingConfigError, match=f"hidden_block = 99; the transformer has {blocks}"):
        _check_model_fits(tiny, TrainConfig(stage="teacher", jepa=JepaConfig(hidden_block=99)))


def _nearest(x: torch.Tensor, ref: torch.Tensor) -> float:
    """Mean over samples of the squared distance (future frames) to the nearest reference."""
    dist = (x[:, None, :, 1:] - ref[None, :, :, 1:]).pow(2).flatten(2).mean(-1)
    return float(dist.min(dim=1).values.mean())


@pytest.mark.slow
def test_tiny_distillation_moves_the_four_step_student_towards_the_teacher() -> None:
    # Two clips share the first frame and end in opposite futures: a bimodal target, where a
    # few-step rollout of the teacher blurs the modes and distribution matching must sharpen it.
    torch.manual_seed(0)
    first = torch.tensor([1.0, -1.0]).view(1, 2, 1, 1, 1)
    d = torch.tensor([1.5, 0.5]).view(1, 2, 1, 1, 1)
    clips = torch.cat([torch.cat([first, d], 2), torch.cat([first, -d], 2)])
    data = clips.repeat(16, 1, 1, 1, 1)
    teacher = TinyVelocityNet(channels=2, grid=(2, 1, 1), width=32)
    opt = torch.optim.Adam(teacher.parameters(), 3e-3)
    fm = FlowMatchingConfig(shift=3.0)
    for _ in range(600):
        eps = torch.randn_like(data)
        s = sample_sigmas(len(data), fm)
        v = teacher(add_noise(data, eps, s), s)
        loss = F.mse_loss(v[:, :, 1:], flow_target(data, eps)[:, :, 1:])
        opt.zero_grad()
        loss.backward()
        opt.step()
    teacher.eval()
    k = 256
    firsts = first.expand(k, -1, -1, -1, -1)
    noise = torch.randn(k, 2, 2, 1, 1, generator=torch.Generator().manual_seed(1))
    reference = euler_sample(teacher, noise, firsts, None, steps=50, shift=3.0)

    dmd = DMD2(teacher, DistillConfig(shift=3.0, lambda_adv=0.0, fake_updates_per_generator=5),
               feature_dim=32)

    def student_error() -> tuple[float, float]:
        x = dmd.sample(firsts, None, shape=reference.shape,
                       generator=torch.Generator().manual_seed(2))
        return _nearest(x, reference), _nearest(x, clips)

    before = student_error()
    opt_g = torch.optim.Adam(dmd.student.parameters(), 5e-5, betas=(0.0, 0.99))
    opt_f = torch.optim.Adam([*dmd.fake_score.parameters(), *dmd.gan_head.parameters()], 1e-3,
                             betas=(0.0, 0.99))
    gen = torch.Generator().manual_seed(3)
    for _ in range(200):
        for _ in range(5):
            loss, _ = dmd.fake_score_loss(data, None, generator=gen)
            opt_f.zero_grad()
            loss.backward()
            opt_f.step()
        loss, _ = dmd.generator_loss(data, None, generator=gen)
        opt_g.zero_grad()
        loss.backward()
        opt_g.step()
    after = student_error()
    # Measured: nearest-teacher-sample error 0.028 -> 0.014, nearest-clip error 0.33 -> 0.24.
    assert after[0] < 0.75 * before[0]
    assert after[1] < 0.9 * before[1]


class CondNet(nn.Module):
    """A real score whose velocity is ``x - 1`` with conditions and ``x`` without them."""

    def __init__(self) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([nn.Identity()])

    def forward(self, x: torch.Tensor, sigma: torch.Tensor, cond: Any = None) -> torch.Tensor:
        return x - 1.0 if cond == "plan" else x


def test_real_guidance_extrapolates_from_the_unconditional_score() -> None:
    x, sigma = torch.zeros(1, 2, 3, 2, 2), torch.tensor([0.5])
    guided = DMD2(CondNet(), DistillConfig(real_guidance=3.0), feature_dim=2)
    v = guided._real_velocity(x, sigma, "plan", "blind")
    assert torch.allclose(v, torch.full_like(x, -3.0))  # v_u + 3 (v - v_u) = 0 + 3 (-1 - 0)
    plain = DMD2(CondNet(), DistillConfig(), feature_dim=2)
    assert torch.allclose(plain._real_velocity(x, sigma, "plan", None), torch.full_like(x, -1.0))
    with pytest.raises(TrainingInputError, match="real_guidance"):
        guided._real_velocity(x, sigma, "plan", None)
    with pytest.raises(TrainingConfigError, match="real_guidance"):
        DistillConfig(real_guidance=0.5)
