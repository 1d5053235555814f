"""Teacher objectives against small hand-computed references (seed eq. 7, section 3.3)."""

from __future__ import annotations

import pytest
import torch

from model.losses import (
    FlowMatchingConfig,
    add_noise,
    depth_latent_loss,
    flow_matching_loss,
    flow_target,
    future_token_mask,
    object_token_weights,
    paired_difference_loss,
    per_token_error,
    project_mask_to_tokens,
    shift_sigma,
    token_timesteps,
)
from model.train_errors import TrainingConfigError, TrainingInputError


def test_shift_fixes_ends_and_moves_towards_noise() -> None:
    s = torch.tensor([0.0, 0.5, 1.0])
    out = shift_sigma(s, 5.0)
    assert out[0] == 0
    assert out[2] == 1
    assert out[1].item() == pytest.approx(2.5 / 3.0)  # 5 * 0.5 / (1 + 4 * 0.5)
    assert torch.equal(shift_sigma(s, 1.0), s)


def test_noise_keeps_first_frame_clean_and_target_is_velocity() -> None:
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, 3, 3, 4, 4, generator=g)
    eps = torch.randn(2, 3, 3, 4, 4, generator=g)
    sigma = torch.tensor([0.25, 1.0])
    xt = add_noise(x0, eps, sigma)
    assert torch.equal(xt[:, :, 0], x0[:, :, 0])
    assert torch.allclose(xt[0, :, 1:], 0.75 * x0[0, :, 1:] + 0.25 * eps[0, :, 1:])
    assert torch.allclose(xt[1, :, 1:], eps[1, :, 1:])
    # The velocity integrates x_sigma: d x / d sigma = eps - x0.
    assert torch.allclose(flow_target(x0, eps), eps - x0)


def test_token_timesteps_zero_on_first_frame() -> None:
    t = token_timesteps(torch.tensor([0.5, 0.1]), (3, 2, 2))
    assert t.shape == (2, 12)
    assert torch.all(t[:, :4] == 0)
    assert torch.allclose(t[0, 4:], torch.full((8,), 500.0))
    assert torch.allclose(t[1, 4:], torch.full((8,), 100.0))


def test_mask_projection_groups_frames_like_the_causal_vae() -> None:
    mask = torch.zeros(1, 9, 8, 8)
    mask[0, 0, 0, 0] = 1  # frame 0 -> latent 0, token (0, 0)
    mask[0, 7, 5, 6] = 1  # frame 7 in frames 5..8 -> latent 2, token (1, 1) of a 2x2 grid
    tokens = project_mask_to_tokens(mask, (3, 2, 2), temporal_stride=4)
    expected = torch.zeros(1, 3, 2, 2)
    expected[0, 0, 0, 0] = 1
    expected[0, 2, 1, 1] = 1
    assert torch.equal(tokens, expected)
    # With a coverage threshold a single pixel in 4 frames x 16 pixels does not count.
    assert project_mask_to_tokens(mask, (3, 2, 2), threshold=0.5)[0, 2, 1, 1] == 0


def test_mask_projection_rejects_wrong_frame_count() -> None:
    with pytest.raises(TrainingInputError, match="8 frames: expected 1 \\+ k \\* 4"):
        project_mask_to_tokens(torch.zeros(1, 8, 8, 8), (3, 2, 2))


def test_weights_have_mean_one_over_valid_tokens_and_ratio_lambda() -> None:
    grid = (3, 2, 2)
    valid = future_token_mask(2, grid)
    m = torch.zeros(2, *grid)
    m[0, 1, 0, 0] = 1  # one object token among 8 valid future tokens
    w = object_token_weights(m, valid, lambda_mask=3.0, has_mask=torch.tensor([True, False]))
    # Hand computation: raw = [3, 1 x 7], mean = 10 / 8 -> w = 2.4 and 0.8.
    assert w[0, 1, 0, 0].item() == pytest.approx(2.4)
    assert w[0, 2, 1, 1].item() == pytest.approx(0.8)
    assert torch.all(w[:, 0] == 0)  # the conditioning frame is not in V
    for b in range(2):
        assert w[b][valid[b]].mean().item() == pytest.approx(1.0)
    assert torch.allclose(w[1][valid[1]], torch.ones(8))  # no mask -> uniform


def test_flow_matching_loss_matches_hand_computation() -> None:
    pred = torch.zeros(1, 1, 2, 2, 2)
    target = torch.zeros(1, 1, 2, 2, 2)
    target[0, 0, 1, 0, 0] = 2.0  # token (1, 0, 0) with patch (1, 1, 1): error 4
    err = per_token_error(pred, target, (1, 1, 1))
    valid = future_token_mask(1, (2, 2, 2))
    m = torch.zeros(1, 2, 2, 2)
    m[0, 1, 0, 0] = 1
    w = object_token_weights(m, valid, lambda_mask=5.0)
    # raw [5, 1, 1, 1] / mean 2 -> w_obj = 2.5; loss = (1/4) * 2.5 * 4 = 2.5
    assert flow_matching_loss(err, w).item() == pytest.approx(2.5)
    uniform = object_token_weights(None, valid, lambda_mask=5.0)
    assert flow_matching_loss(err, uniform).item() == pytest.approx(1.0)


def test_depth_loss_skips_samples_without_depth() -> None:
    pred = torch.zeros(2, 2, 1, 2, 2, requires_grad=True)
    target = torch.ones(2, 2, 1, 2, 2)
    target[1] = 3.0
    assert depth_latent_loss(pred, target).item() == pytest.approx(5.0)
    assert depth_latent_loss(pred, target, torch.tensor([True, False])).item() == pytest.approx(1.0)
    none = depth_latent_loss(pred, target, torch.tensor([False, False]))
    none.backward()
    assert none.item() == 0
    assert pred.grad is not None


def test_config_errors_name_the_field() -> None:
    with pytest.raises(TrainingConfigError, match=r"lambda_mask = 0\.5; expected >= 1"):
        FlowMatchingConfig(lambda_mask=0.5)
    with pytest.raises(TrainingConfigError, match="shift = 0"):
        FlowMatchingConfig(shift=0)


def test_paired_term_is_the_weighted_error_of_the_difference_of_errors() -> None:
    target = torch.randn(4, 2, 2, 2, 2)
    shared = torch.randn(1, 2, 2, 2, 2)  # an error both clips of a pair make
    pred = target + shared
    shared_only = paired_difference_loss(pred, target, torch.ones(4, 2, 2, 2), (1, 1, 1))
    assert shared_only.item() == pytest.approx(0.0, abs=1e-12)
    pred = target.clone()
    pred[0, :, 1, 0, 0] += 2.0  # pair 0's first clip alone is wrong at one token: diff^2 = 4
    loss = paired_difference_loss(pred, target, torch.ones(4, 2, 2, 2), (1, 1, 1))
    assert loss.item() == pytest.approx(4.0 / 8 / 2)  # one token of 8, mean over 2 pairs
    w = torch.ones(4, 2, 2, 2)
    w[0:2, 1, 0, 0] = 3.0
    weighted = paired_difference_loss(pred, target, w, (1, 1, 1))
    assert weighted.item() == pytest.approx(3 * 4.0 / 8 / 2)  # the pair's mean weight, 3
    with pytest.raises(TrainingInputError, match="pairs in rows 2i and 2i \\+ 1"):
        paired_difference_loss(pred[:3], target[:3], w[:3], (1, 1, 1))
    with pytest.raises(TrainingConfigError, match="pair_weight = -1"):
        FlowMatchingConfig(pair_weight=-1.0)
