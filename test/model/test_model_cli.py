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
