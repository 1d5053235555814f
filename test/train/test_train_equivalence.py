"""The training-time student rollout is the inference sampler (one clip, same noise)."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from dreamx_phi_ros.evaluation.models import action_blind
from model.checkpoint import build_model
from model.config import preset
from model.distill import DMD2, DistillConfig
from model.sampler import sample_student
from model.trainer import VelocityNet


def test_dmd2_student_rollout_matches_model_sampler() -> None:
    torch.set_num_threads(1)
    parts = build_model(preset("tiny"), seed=0)
    net = VelocityNet(parts.transformer).eval()
    dmd = DMD2(net, DistillConfig(), feature_dim=parts.config.transformer.inner_dim)
    g = torch.Generator().manual_seed(0)
    # Non-zero branch outputs so the actions matter in the comparison.
    with torch.no_grad():
        for p in dmd.student.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    shape = torch.Size((1, 4, 3, 4, 4))
    first = torch.randn(1, 4, 1, 4, 4, generator=g)
    eye = torch.eye(4).expand(1, 2, 3, 4, 4).clone()
    eye[..., 0, 3] = torch.linspace(0, 1, 3)
    cond = {"text": torch.randn(1, 8, 16, generator=g), "A": eye, "A_inv": torch.linalg.inv(eye),
            "g": torch.rand(1, 2, 3, generator=g)}
    ours = dmd.sample(first, cond, shape=shape, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        ref = sample_student(lambda x, t: dmd.student(x, t / 1000.0, cond), first, shape,
                             timesteps=(1000, 750, 500, 250), shift=5.0,
                             generator=torch.Generator().manual_seed(5))
    diff = (ours - ref).abs()
    print(f"max {float(diff.max()):.3g} mean {float(diff.mean()):.3g}")
    assert float(diff.max()) < 1e-4, (float(diff.max()), float(diff.mean()))
    assert float(ours[:, :, 1:].abs().mean()) > 0.1  # a real rollout, not zeros


def test_cached_actions_match_the_predictor_rule_for_a_missing_arm(tmp_path: object) -> None:
    import numpy as np

    from model.data import Clip
    from model.latent_cache import build_cache
    from model.prope import ActionInputs
    from model.trainer import recipe

    parts = build_model(preset("tiny"), seed=0)
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (2, 9, 1, 1))
    poses[1, :, :3, 3] = np.cumsum(rng.normal(0, 0.01, (9, 3)), axis=0) + np.array([0.3, 0.1, 0.2])
    grippers = np.zeros((2, 9))
    grippers[1] = np.linspace(0, 1, 9)  # left arm missing: identity poses, g = 0
    clip = Clip(frames=np.zeros((9, 32, 32, 3), np.uint8), instruction="x", episode=0,
                poses=poses, grippers=grippers)
    cache = build_cache(parts, [clip], [0], recipe("teacher", "tiny"), torch.device("cpu"),
                        show=False)
    ref = ActionInputs.from_plans(poses[None], grippers[None])
    assert torch.allclose(cache.A, ref.A, atol=1e-6)
    assert torch.allclose(cache.g, ref.g, atol=1e-6)


def test_conditions_without_actions_give_the_action_blind_velocity() -> None:
    """The real score's unconditional call (action guidance) equals zeroing every branch."""
    torch.set_num_threads(1)
    parts = build_model(preset("tiny"), seed=0)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in parts.transformer.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    net = VelocityNet(parts.transformer).eval()
    x = torch.randn(1, 4, 3, 4, 4, generator=g)
    sigma = torch.tensor([0.6])
    eye = torch.eye(4).expand(1, 2, 3, 4, 4).clone()
    eye[..., 1, 3] = torch.linspace(0, 1, 3)
    cond = {"text": torch.randn(1, 8, 16, generator=g), "A": eye, "A_inv": torch.linalg.inv(eye),
            "g": torch.rand(1, 2, 3, generator=g)}
    blind = action_blind(SimpleNamespace(transformer=parts.transformer))  # the eval's baseline
    with torch.no_grad():
        with_plan = net(x, sigma, cond)
        without = net(x, sigma, {"text": cond["text"]})
        zeroed = VelocityNet(blind.transformer).eval()(x, sigma, cond)
    assert torch.allclose(without, zeroed, atol=1e-6)
    assert not torch.allclose(with_plan, without, atol=1e-4)  # the plan did matter
