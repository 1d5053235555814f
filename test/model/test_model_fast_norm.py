"""The written-out RMS norm: diffusers' outputs, only at CPU inference, switched once."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from diffusers.models.autoencoders.autoencoder_kl_wan import WanRMS_norm
from model_helpers import assert_decode_gradients_unchanged, random_poses

from model.checkpoint import build_model
from model.config import ModelConfig
from model.fast_norm import FastWanRMSNorm, use_diffusers_rms_norm, use_fast_rms_norm
from model.predictor import Predictor


def _channel_first_norms(module: torch.nn.Module) -> int:
    return sum(isinstance(m, WanRMS_norm) and m.channel_first for m in module.modules())


@pytest.mark.parametrize(("images", "bias"), [(True, False), (False, False), (False, True)])
def test_one_norm_matches_diffusers(images: bool, bias: bool) -> None:
    g = torch.Generator().manual_seed(0)
    norm = WanRMS_norm(6, images=images, bias=bias)
    with torch.no_grad():
        norm.gamma.copy_(torch.randn(norm.gamma.shape, generator=g))
        if bias:
            norm.bias.copy_(torch.randn(norm.gamma.shape, generator=g))
    x = torch.randn((2, 6, 5, 7) if images else (2, 6, 3, 5, 7), generator=g)
    x[0, :, 0] = 0.0  # a zero vector: F.normalize's eps keeps it finite, and so must ours
    with torch.no_grad():
        want = norm(x)
        assert use_fast_rms_norm(norm) == 1
        assert type(norm) is FastWanRMSNorm
        got = norm(x)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_the_vae_encodes_and_decodes_as_before_and_switches_each_norm_once(tiny: ModelConfig
                                                                          ) -> None:
    vae = build_model(tiny, seed=0).vae.eval()
    g = torch.Generator().manual_seed(0)
    video = torch.rand(2, 3, 5, tiny.height, tiny.width, generator=g) * 2 - 1
    z = torch.randn(2, tiny.vae.z_dim, 3, *tiny.latent_size, generator=g)
    with torch.no_grad():
        enc, dec = vae.encode(video), vae.decode(z)
    norms = _channel_first_norms(vae)
    assert use_fast_rms_norm(vae) == norms > 0
    assert use_fast_rms_norm(vae) == 0  # already switched
    with torch.no_grad():
        torch.testing.assert_close(vae.encode(video), enc, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(vae.decode(z), dec, rtol=1e-4, atol=1e-5)
    assert use_diffusers_rms_norm(vae) == norms
    assert use_diffusers_rms_norm(vae) == 0
    assert not any(isinstance(m, FastWanRMSNorm) for m in vae.modules())


def test_training_keeps_diffusers_norm_and_its_gradients(tiny: ModelConfig) -> None:
    assert_decode_gradients_unchanged(tiny, use_fast_rms_norm)


def test_a_deep_copy_keeps_the_class_and_its_own_weights(tiny: ModelConfig) -> None:
    vae = build_model(tiny, seed=0).vae.eval()
    use_fast_rms_norm(vae)
    twin = copy.deepcopy(vae)
    assert sum(isinstance(m, FastWanRMSNorm) for m in twin.modules()) == _channel_first_norms(vae)
    z = torch.randn(1, tiny.vae.z_dim, 2, *tiny.latent_size, generator=torch.Generator()
                    .manual_seed(2))
    with torch.no_grad():
        before = vae.decode(z)
        for m in twin.modules():
            if isinstance(m, FastWanRMSNorm):
                m.gamma.mul_(0.5)
        halved = twin.decode(z)
        torch.testing.assert_close(vae.decode(z), before)  # the original is untouched
    assert not torch.allclose(halved, before, atol=1e-3)


def test_predictor_uses_it_by_default_with_the_same_predictions(tiny: ModelConfig) -> None:
    fast = Predictor.from_config(tiny, seed=0)
    plain = Predictor.from_config(tiny, seed=0, fast_norm=False)
    assert fast.fast_norms == _channel_first_norms(fast.vae) > 0
    assert plain.fast_norms == 0
    rng = np.random.default_rng(0)
    T = tiny.max_frames
    frame = rng.integers(0, 256, (*fast.image_size, 3), dtype=np.uint8)
    poses, grips = random_poses(rng, (2, T)), rng.uniform(0, 1, size=(2, T))
    a = fast.predict(frame, "stack", poses, grips, seed=5)
    b = plain.predict(frame, "stack", poses, grips, seed=5)
    assert a.shape == b.shape
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1  # uint8 rounding of a 1e-6 difference


def test_bench_conv_compares_the_norms(capsys: pytest.CaptureFixture[str]) -> None:
    from bench import conv

    assert conv.main(["--kernel", "norm", "--preset", "tiny", "--repeats", "1",
                      "--repeats-many", "1"]) == 0
    out = capsys.readouterr().out
    for k in (1, 8):
        assert f"K={k} diffusers" in out
        assert f"K={k} fast" in out
        assert f"K={k}: fast / diffusers = " in out
