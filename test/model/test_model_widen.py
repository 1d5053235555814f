"""`model.widen`: a widened VAE computes what the old one does, and its new channels can train."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dreamx_phi_ros.cli import main
from model.checkpoint import load_checkpoint
from model.config import VAEConfig, preset
from model.vae import build_vae
from model.widen import WidenError, widen_vae


def _trained_looking(config: VAEConfig, seed: int = 1) -> torch.nn.Module:
    """A VAE whose every parameter (gammas and biases included) is off its initial value."""
    torch.manual_seed(seed)
    vae = build_vae(config).eval()
    with torch.no_grad():
        for p in vae.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return vae


@pytest.mark.parametrize(("base", "decoder"), [(8, None), (4, 8), (6, 12)])
def test_widened_vae_encodes_and_decodes_as_before(base: int, decoder: int | None) -> None:
    old = preset("tiny").vae  # base 4, residual, with the attention of the mid blocks
    new = dataclasses.replace(old, base_dim=base, decoder_base_dim=decoder)
    vae = _trained_looking(old)
    wide = widen_vae(vae, old, new, seed=3).eval()
    assert sum(p.numel() for p in wide.parameters()) > sum(p.numel() for p in vae.parameters())
    x = torch.rand(1, 3, 9, 32, 32, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.no_grad():
        z, z_wide = vae.encode(x).latent_dist.mode(), wide.encode(x).latent_dist.mode()
        torch.testing.assert_close(z_wide, z, atol=1e-5, rtol=1e-5)
        # A mid-range latent, so that the decoder's output clamp does not hide differences.
        y = vae.decode(0.3 * z, return_dict=False)[0]
        torch.testing.assert_close(wide.decode(0.3 * z, return_dict=False)[0], y,
                                   atol=1e-5, rtol=1e-5)
    assert (y.abs() < 0.99).float().mean() > 0.05


def test_the_new_channels_get_gradient() -> None:
    old = preset("tiny").vae
    new = dataclasses.replace(old, base_dim=8)
    wide = widen_vae(_trained_looking(old), old, new)
    x = torch.rand(1, 3, 5, 32, 32) * 2 - 1
    out = wide.decode(wide.encode(x).latent_dist.mode(), return_dict=False)[0]
    (out - x).square().mean().backward()
    for name, param in wide.named_parameters():
        if name in ("encoder.conv_in.weight", "decoder.conv_in.weight"):
            assert param.grad is not None
            assert param.grad[4:].abs().sum() > 0, name  # the rows of the 4 new channels


def test_widening_refuses_other_changes_by_name() -> None:
    old = preset("tiny").vae
    vae = build_vae(old)
    with pytest.raises(WidenError, match="only in base_dim and decoder_base_dim"):
        widen_vae(vae, old, dataclasses.replace(old, base_dim=8, z_dim=8))
    with pytest.raises(WidenError, match="narrower"):
        widen_vae(vae, old, dataclasses.replace(old, base_dim=2))


def test_model_widen_vae_command(tmp_path, capsys) -> None:
    a = tmp_path / "a"
    assert main(["model", "init", "--preset", "tiny", "--seed", "1", str(a)]) == 0
    assert main(["model", "widen-vae", str(a), str(tmp_path / "w"), "--base-dim", "8"]) == 0
    base, got = load_checkpoint(a), load_checkpoint(tmp_path / "w")
    assert got.config == dataclasses.replace(
        base.config, vae=dataclasses.replace(base.config.vae, base_dim=8))
    for k, v in base.transformer.state_dict().items():
        assert torch.equal(got.transformer.state_dict()[k], v), k
    x = torch.rand(1, 3, 5, 32, 32) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(got.vae.encode(x), base.vae.encode(x), atol=1e-5, rtol=1e-5)
    capsys.readouterr()
    assert main(["model", "widen-vae", str(a), str(tmp_path / "n"), "--base-dim", "2"]) == 2
    assert "narrower" in capsys.readouterr().err
