"""`dreamx-phi model`: init, info and convert-diffusers through the real CLI entry point."""

from __future__ import annotations

import torch
from diffusers import AutoencoderKLWan, WanTransformer3DModel

from dreamx_phi_ros.cli import main
from model.checkpoint import load_checkpoint
from model.config import preset


def test_model_init_and_info(tmp_path, capsys) -> None:
    out = tmp_path / "ckpt"
    assert main(["model", "init", "--preset", "tiny", str(out)]) == 0
    assert load_checkpoint(out).config == preset("tiny")
    assert main(["model", "info", str(out)]) == 0
    assert "tiny, 32x32, up to 9 frames" in capsys.readouterr().out
    assert main(["model", "init", "--preset", "tiny", str(out)]) == 2  # exists: a clean error
    assert "already exists" in capsys.readouterr().err
    assert main(["model", "init", "--preset", "nope", str(tmp_path / "x")]) == 2
    assert "unknown model preset 'nope'" in capsys.readouterr().err


def test_model_convert_diffusers(tmp_path) -> None:
    cfg = preset("tiny")
    torch.manual_seed(0)
    WanTransformer3DModel(**cfg.transformer.diffusers_kwargs()).save_pretrained(
        tmp_path / "wan" / "transformer")
    AutoencoderKLWan(**cfg.vae.diffusers_kwargs()).save_pretrained(tmp_path / "wan" / "vae")
    out = tmp_path / "ours"
    assert main(["model", "convert-diffusers", str(tmp_path / "wan"), str(out),
                 "--base", "tiny"]) == 0
    assert load_checkpoint(out).config.transformer == cfg.transformer


def test_model_with_vae_from_a_folder_and_from_a_training_file(tmp_path, capsys) -> None:
    from safetensors.torch import save_file

    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["model", "init", "--preset", "tiny", "--seed", "1", str(a)]) == 0
    assert main(["model", "init", "--preset", "tiny", "--seed", "2", str(b)]) == 0
    base, other = load_checkpoint(a), load_checkpoint(b)
    assert main(["model", "with-vae", str(a), str(tmp_path / "ab"), "--vae", str(b)]) == 0
    got = load_checkpoint(tmp_path / "ab")
    for k, v in got.vae.vae.state_dict().items():
        assert torch.equal(v, other.vae.vae.state_dict()[k]), k
    for k, v in got.transformer.state_dict().items():
        assert torch.equal(v, base.transformer.state_dict()[k]), k
    # A VAE training checkpoint stores the weights under "vae." (weights.safetensors).
    file = tmp_path / "weights.safetensors"
    save_file({f"vae.{k}": v.contiguous() for k, v in other.vae.vae.state_dict().items()},
              str(file))
    assert main(["model", "with-vae", str(a), str(tmp_path / "af"), "--vae", str(file)]) == 0
    got = load_checkpoint(tmp_path / "af")
    assert all(torch.equal(v, other.vae.vae.state_dict()[k])
               for k, v in got.vae.vae.state_dict().items())
    save_file({"vae.nope": torch.zeros(1)}, str(tmp_path / "bad.safetensors"))
    capsys.readouterr()
    assert main(["model", "with-vae", str(a), str(tmp_path / "x"), "--vae",
                 str(tmp_path / "bad.safetensors")]) == 2
    assert "does not match the model" in capsys.readouterr().err
    assert main(["model", "with-vae", str(a), str(tmp_path / "y"), "--vae",
                 str(tmp_path / "missing")]) == 2
    assert "expected a checkpoint folder or a .safetensors file" in capsys.readouterr().err
