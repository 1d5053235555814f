"""`dreamx-phi model`: init, info and convert-diffusers through the real CLI entry point."""

from __future__ import annotations

import json
import shutil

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


def test_model_with_trained_on_records_and_keeps_the_weights(tmp_path, capsys) -> None:
    from model.config import TrainedOnConfig

    src, out = tmp_path / "ckpt", tmp_path / "recorded"
    assert main(["model", "init", "--preset", "tiny", str(src)]) == 0
    assert main(["model", "info", str(src)]) == 0
    assert "trained on: not recorded" in capsys.readouterr().out
    assert main(["model", "with-trained-on", str(src), str(out), "--cameras", "front_close",
                 "--plan-poses", "action", "--plan-gripper", "action",
                 "--frame-period", "0.2"]) == 0
    assert ("trained on: cameras ['front_close'], plan poses action, plan gripper action, "
            "frames 0.2 s apart") in capsys.readouterr().out
    before, after = load_checkpoint(src), load_checkpoint(out)
    assert after.config.trained_on == TrainedOnConfig(cameras=("front_close",),
                                                      plan_poses="action", plan_gripper="action",
                                                      frame_period_s=0.2)
    for a, b in zip(before.transformer.state_dict().values(),
                    after.transformer.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert main(["model", "with-trained-on", str(src), str(tmp_path / "bad"), "--cameras", "a",
                 "a", "--plan-poses", "state", "--plan-gripper", "state"]) == 2
    assert "TrainedOnConfig.cameras" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_model_init_from_a_config_file(tmp_path, capsys) -> None:
    """A config.json with a wider VAE gives a checkpoint of that architecture; a config that
    breaks the latent interface (z_dim vs the transformer's channels) is refused by name."""
    cfg = preset("tiny").to_dict()
    cfg["vae"]["base_dim"] = 8
    (tmp_path / "wide.json").write_text(json.dumps(cfg))
    out = tmp_path / "wide"
    assert main(["model", "init", str(out), "--config", str(tmp_path / "wide.json")]) == 0
    parts = load_checkpoint(out)
    assert parts.config.vae.base_dim == 8
    assert parts.config.transformer == preset("tiny").transformer
    assert (sum(p.numel() for p in parts.vae.parameters())
            > sum(p.numel() for p in _preset_checkpoint(tmp_path, "tiny").vae.parameters()))
    cfg["vae"]["z_dim"] = 8
    (tmp_path / "bad.json").write_text(json.dumps(cfg))
    assert main(["model", "init", str(tmp_path / "bad"), "--config", str(tmp_path / "bad.json")]) == 2
    assert "transformer.in_channels" in capsys.readouterr().err
    assert main(["model", "init", str(tmp_path / "none"), "--config", str(tmp_path / "no.json")]) == 2
    assert "cannot read the model config" in capsys.readouterr().err


def _preset_checkpoint(tmp_path, name: str):
    out = tmp_path / f"preset-{name}"
    assert main(["model", "init", "--preset", name, str(out)]) == 0
    return load_checkpoint(out)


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


def test_model_export_matches_the_trainers_own_export(tmp_path, capsys) -> None:
    from model.data import SyntheticClips
    from model.trainer import recipe, train

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        init = tmp_path / "init"
        assert main(["model", "init", "--preset", "tiny", "--seed", "3", str(init)]) == 0
        cfg = recipe("teacher", "tiny", steps=4, checkpoint_every=2, held_out_episodes=0)
        run = tmp_path / "run"
        train(cfg, SyntheticClips(2, frames=9, height=32, width=32), run, init=init,
              show_progress=False, log=lambda _: None)
    finally:
        torch.set_num_threads(before)
    # The step-4 checkpoint exported here equals the trainer's model/ after step 4 ...
    assert main(["model", "export", str(run), str(tmp_path / "ours"), "--init", str(init)]) == 0
    ours, theirs = load_checkpoint(tmp_path / "ours"), load_checkpoint(run / "model")
    assert ours.config == theirs.config
    for k, v in theirs.transformer.state_dict().items():
        assert torch.equal(ours.transformer.state_dict()[k], v), k
    for k, v in theirs.vae.vae.state_dict().items():
        assert torch.equal(ours.vae.vae.state_dict()[k], v), k
    # Without --init, the init the checkpoint records (the seed-3 folder, not the preset's seed 0).
    assert json.loads((run / "run.json").read_text())["init"] == str(init.resolve())
    assert main(["model", "export", str(run), str(tmp_path / "recorded")]) == 0
    recorded = load_checkpoint(tmp_path / "recorded")
    for k, v in theirs.vae.vae.state_dict().items():
        assert torch.equal(recorded.vae.vae.state_dict()[k], v), k
    # ... and an earlier checkpoint's live weights differ from the EMA of the last.
    assert main(["model", "export", str(run / "checkpoints" / "step-0000002"),
                 str(tmp_path / "live2"), "--init", str(init), "--weights", "live"]) == 0
    live2 = load_checkpoint(tmp_path / "live2").transformer.state_dict()
    assert any(not torch.equal(live2[k], v) for k, v in theirs.transformer.state_dict().items())
    capsys.readouterr()
    # Wrong init (another preset), a non-checkpoint folder: clean errors naming the problem.
    other = tmp_path / "other"
    assert main(["model", "init", "--preset", "sim-small", str(other)]) == 0
    assert main(["model", "export", str(run), str(tmp_path / "x"), "--init", str(other)]) == 2
    assert "does not match the model" in capsys.readouterr().err
    assert main(["model", "export", str(init), str(tmp_path / "y")]) == 2
    assert "not a training checkpoint" in capsys.readouterr().err
    fake = tmp_path / "vae_run" / "step-0000001"
    fake.mkdir(parents=True)
    (fake / "state.json").write_text('{"step": 1, "config": {"stage": "vae", "model": "tiny"}}')
    assert main(["model", "export", str(fake), str(tmp_path / "z")]) == 2
    assert "only teacher and distill checkpoints" in capsys.readouterr().err
    init.rename(tmp_path / "moved")
    assert main(["model", "export", str(run), str(tmp_path / "w")]) == 2
    assert "which is not a folder any more; pass --init" in capsys.readouterr().err
    assert main(["model", "export", str(run), str(tmp_path / "w"), "--init",
                 str(tmp_path / "moved")]) == 0


def test_model_with_gripper_gate_copies_every_tensor_and_predicts_as_before(tmp_path,
                                                                            capsys) -> None:
    from model_helpers import tiny_inputs

    from model.checkpoint import build_model, save_checkpoint
    from model.prope import PRoPEBranch

    parts = build_model(preset("tiny"), seed=3)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # live branches, as after training: the copy must keep them
        for m in parts.transformer.modules():
            if isinstance(m, PRoPEBranch):
                for p in (m.to_out.weight, m.gripper.weight, m.gripper.bias):
                    p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    a = save_checkpoint(tmp_path / "a", parts)
    assert main(["model", "with-gripper-gate", str(a), str(tmp_path / "gated")]) == 0
    base, got = load_checkpoint(a), load_checkpoint(tmp_path / "gated")
    assert not base.config.action.gripper_gate
    assert got.config.action.gripper_gate
    own = base.transformer.state_dict()
    gates = [k for k in got.transformer.state_dict() if ".gripper_gate." in k]
    assert gates
    for k, v in got.transformer.state_dict().items():
        if k in gates:
            assert not v.any(), k
        else:
            assert torch.equal(v, own[k]), k
    latents, timestep, text, actions, _ = tiny_inputs(base.config)
    with torch.no_grad():
        torch.testing.assert_close(got.transformer.eval()(latents, timestep, text, actions).sample,
                                   base.transformer.eval()(latents, timestep, text,
                                                           actions).sample, atol=0, rtol=0)
    capsys.readouterr()
    assert main(["model", "with-gripper-gate", str(tmp_path / "gated"), str(tmp_path / "x")]) == 2
    assert "already has gripper gates" in capsys.readouterr().err


def test_a_damaged_weights_file_is_named_by_with_vae_and_export(tmp_path, capsys) -> None:
    ckpt = tmp_path / "ckpt"
    assert main(["model", "init", "--preset", "tiny", str(ckpt)]) == 0
    data = (ckpt / "vae.safetensors").read_bytes()
    half = tmp_path / "weights.safetensors"
    half.write_bytes(data[: len(data) // 2])  # a copy cut short
    capsys.readouterr()
    assert main(["model", "with-vae", str(ckpt), str(tmp_path / "x"), "--vae", str(half)]) == 2
    assert f"{half}: not a valid safetensors file" in capsys.readouterr().err
    step = tmp_path / "run" / "checkpoints" / "step-0000001"
    step.mkdir(parents=True)
    (step / "state.json").write_text('{"step": 1, "config": {"stage": "teacher", "model": "tiny"}}')
    (step / "ema.safetensors").write_bytes(data[: len(data) // 2])
    assert main(["model", "export", str(step), str(tmp_path / "y")]) == 2
    assert f"{step / 'ema.safetensors'}: not a valid safetensors file" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert not (tmp_path / "y").exists()
    (step / "state.json").write_text(
        '{"step": 1, "config": {"stage": "teacher", "model": "tiny", "seed": "zero"}}')
    assert main(["model", "export", str(step), str(tmp_path / "y")]) == 2
    assert "state.json config seed='zero'; expected a whole number" in capsys.readouterr().err


def test_copies_that_keep_the_vae_keep_the_tiny_decoder(tmp_path, capsys) -> None:
    from model.tiny_decoder import (
        TinyDecoder,
        TinyDecoderConfig,
        load_tiny_decoder,
        save_tiny_decoder,
        vae_fingerprint,
    )

    ckpt = tmp_path / "ckpt"
    assert main(["model", "init", "--preset", "tiny", str(ckpt)]) == 0
    save_tiny_decoder(ckpt, TinyDecoder(TinyDecoderConfig(
        z_dim=4, channels=(8, 6, 4), vae_sha256=vae_fingerprint(ckpt))))
    want = load_tiny_decoder(ckpt).state_dict()
    for command in (["with-trained-on", str(ckpt), str(tmp_path / "rec"), "--cameras", "angle",
                     "--plan-poses", "state", "--plan-gripper", "state"],
                    ["deepen", str(ckpt), str(tmp_path / "deep"), "--layers", "4"],
                    ["with-gripper-gate", str(ckpt), str(tmp_path / "gate")]):
        assert main(["model", *command]) == 0
        got = load_tiny_decoder(tmp_path / command[2]).state_dict()  # fitted to the same VAE
        assert all(torch.equal(got[k], v) for k, v in want.items()), command[0]
    assert main(["model", "widen-vae", str(ckpt), str(tmp_path / "wide"), "--base-dim", "6"]) == 0
    assert not (tmp_path / "wide" / "tiny_decoder").exists()  # fitted to the narrower VAE
    capsys.readouterr()
    assert main(["model", "info", str(tmp_path / "rec")]) == 0
    assert "tiny decoder 0.00 M; trained on" in capsys.readouterr().out
    shutil.copytree(ckpt / "tiny_decoder", tmp_path / "wide" / "tiny_decoder")
    assert main(["model", "info", str(tmp_path / "wide")]) == 0
    assert "; tiny decoder refused: " in capsys.readouterr().out
