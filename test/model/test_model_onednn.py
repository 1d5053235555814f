"""oneDNN 3D convolutions: the same outputs as PyTorch's own, only at inference, switched once."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from model_helpers import assert_decode_gradients_unchanged, random_poses

from model.checkpoint import build_model
from model.config import ModelConfig
from model.onednn import onednn_available, use_native_conv3d, use_onednn_conv3d
from model.predictor import Predictor

pytestmark = pytest.mark.skipif(not onednn_available(), reason="this PyTorch has no oneDNN")


def test_decode_matches_native_and_switches_each_conv_once(tiny: ModelConfig) -> None:
    vae = build_model(tiny, seed=0).vae.eval()
    z = torch.randn(2, tiny.vae.z_dim, 3, *tiny.latent_size, generator=torch.Generator()
                    .manual_seed(0))
    with torch.no_grad():
        native = vae.decode(z)
    convs = sum(isinstance(m, torch.nn.Conv3d) for m in vae.modules())
    assert use_onednn_conv3d(vae) == convs > 0
    assert use_onednn_conv3d(vae) == 0  # already switched
    calls: list[str] = []
    hook = torch.ops.aten.mkldnn_convolution.default

    class Spy(torch.utils._python_dispatch.TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
            if func is hook:
                calls.append("onednn")
            return func(*args, **(kwargs or {}))

    with torch.no_grad(), Spy():
        fast = vae.decode(z)
    assert len(calls) >= convs  # the decoder's convolutions did go through oneDNN
    torch.testing.assert_close(fast, native, rtol=1e-4, atol=1e-4)
    assert use_native_conv3d(vae) == convs
    assert use_native_conv3d(vae) == 0


def test_training_keeps_pytorch_convolution_and_its_gradients(tiny: ModelConfig) -> None:
    assert_decode_gradients_unchanged(tiny, use_onednn_conv3d)


def test_predictor_uses_onednn_by_default_with_the_same_predictions(tiny: ModelConfig) -> None:
    fast = Predictor.from_config(tiny, seed=0)
    slow = Predictor.from_config(tiny, seed=0, onednn=False)
    assert fast.onednn_convs > 0
    assert slow.onednn_convs == 0
    rng = np.random.default_rng(0)
    T = tiny.max_frames
    frame = rng.integers(0, 256, (*fast.image_size, 3), dtype=np.uint8)
    poses, grips = random_poses(rng, (2, T)), rng.uniform(0, 1, size=(2, T))
    a = fast.predict(frame, "stack", poses, grips, seed=5)
    b = slow.predict(frame, "stack", poses, grips, seed=5)
    assert a.shape == b.shape
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1  # uint8 rounding of a 1e-6 difference


def test_bench_conv_prints_both_kernels_and_their_ratio(capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    from bench import conv

    assert conv.main(["--preset", "tiny", "--repeats", "1", "--repeats-many", "1"]) == 0
    out = capsys.readouterr().out
    for k in (1, 8):
        assert f"K={k} native" in out
        assert f"K={k} oneDNN" in out
        assert f"K={k}: oneDNN / native = " in out


def test_a_deep_copy_computes_with_its_own_weights(tiny: ModelConfig) -> None:
    import copy

    vae = build_model(tiny, seed=0).vae.eval()
    use_onednn_conv3d(vae)
    twin = copy.deepcopy(vae)  # as the evaluation copies a model to zero its action branch
    z = torch.randn(1, tiny.vae.z_dim, 2, *tiny.latent_size, generator=torch.Generator()
                    .manual_seed(2))
    with torch.no_grad():
        before = vae.decode(z)
        for m in twin.modules():
            if isinstance(m, torch.nn.Conv3d):
                m.weight.mul_(0.5)
        halved = twin.decode(z)
        torch.testing.assert_close(vae.decode(z), before)  # the original is untouched
    assert not torch.allclose(halved, before, atol=1e-3)
