"""Checkpoints: round trip, pickle refusal, key errors by name, the diffusers-format loader, 5B."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from diffusers import AutoencoderKLWan, WanTransformer3DModel
from model_helpers import random_poses, tiny_inputs
from safetensors.torch import load_file, save_file

from model.checkpoint import build_model, load_checkpoint, load_diffusers_wan, save_checkpoint
from model.config import ModelConfig, preset
from model.errors import CheckpointError
from model.predictor import Predictor
from model.prope import PRoPEBranch
from model.transformer import DreamXTransformer


def trained_like(cfg: ModelConfig):  # type: ignore[no-untyped-def]
    parts = build_model(cfg, seed=0)
    with torch.no_grad():
        for m in parts.transformer.modules():
            if isinstance(m, PRoPEBranch):
                m.to_out.weight.normal_()
                m.gripper.weight.normal_()
    return parts


def test_round_trip_is_exact(tiny: ModelConfig, tmp_path) -> None:
    parts = trained_like(tiny)
    path = save_checkpoint(tmp_path / "ckpt", parts)
    assert sorted(p.name for p in path.iterdir()) == [
        "config.json", "text_encoder.safetensors", "transformer.safetensors", "vae.safetensors"]
    assert not list(tmp_path.glob(".ckpt*"))  # no temp folder left behind
    loaded = load_checkpoint(path)
    assert loaded.config == tiny
    for a, b in ((parts.transformer, loaded.transformer), (parts.vae, loaded.vae),
                 (parts.text_encoder, loaded.text_encoder)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    latents, timestep, text, actions, _ = tiny_inputs(tiny)
    with torch.no_grad():
        ref = parts.transformer.eval()(latents, timestep, text, actions, depth=True)
        out = loaded.transformer(latents, timestep, text, actions, depth=True)
    torch.testing.assert_close(out.sample, ref.sample, atol=0, rtol=0)
    # through the Predictor
    pr_a = Predictor(parts)
    pr_b = Predictor.from_checkpoint(path)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    poses, grips = random_poses(rng, (2, 5)), rng.uniform(size=(2, 5))
    np.testing.assert_array_equal(pr_a.predict(frame, "go", poses, grips),
                                  pr_b.predict(frame, "go", poses, grips))
    with pytest.raises(CheckpointError, match="already exists"):
        save_checkpoint(path, parts)
    save_checkpoint(path, parts, overwrite=True)


def test_overwrite_refuses_a_file_in_the_way(tiny: ModelConfig, tmp_path) -> None:
    (tmp_path / "ckpt").write_text("notes")
    with pytest.raises(CheckpointError, match=r"ckpt: exists and is not a folder"):
        save_checkpoint(tmp_path / "ckpt", build_model(tiny), overwrite=True)
    assert (tmp_path / "ckpt").read_text() == "notes"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # nothing half-written


def test_pickles_are_refused(tiny: ModelConfig, tmp_path) -> None:
    path = save_checkpoint(tmp_path / "ckpt", build_model(tiny))
    torch.save({"x": torch.zeros(1)}, path / "transformer.bin")
    with pytest.raises(CheckpointError,
                       match=r"refusing to load pickled weights \[.transformer.bin.\]"):
        load_checkpoint(path)
    (path / "transformer.bin").unlink()

    class Boom:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (pytest.fail, ("unpickled!",))

    (path / "transformer.safetensors").write_bytes(pickle.dumps(Boom()))
    with pytest.raises(CheckpointError, match=r"transformer\.safetensors: not a valid safetensors"):
        load_checkpoint(path)


def test_key_errors_are_named(tiny: ModelConfig, tmp_path) -> None:
    path = save_checkpoint(tmp_path / "ckpt", build_model(tiny))
    file = path / "transformer.safetensors"
    good = load_file(str(file))
    bad = dict(good)
    bad["blocks.0.action_branch.to_q.weight"] = torch.zeros(3, 3)
    save_file(bad, str(file))
    with pytest.raises(CheckpointError, match=r"mis-shaped tensor\(s\): blocks.0.action_branch."
                       r"to_q.weight \(3, 3\) \(expected \(32, 32\)\)"):
        load_checkpoint(path)
    bad = dict(good)
    del bad["proj_out.bias"]
    bad["extra.weight"] = torch.zeros(1)
    save_file(bad, str(file))
    with pytest.raises(CheckpointError, match=r"missing tensor\(s\): proj_out.bias; "
                       r"unexpected tensor\(s\): extra.weight"):
        load_checkpoint(path)
    (path / "vae.safetensors").unlink()
    save_file(good, str(file))
    with pytest.raises(CheckpointError, match=r"vae\.safetensors: missing"):
        load_checkpoint(path)


def test_a_tensor_of_another_kind_of_dtype_or_not_finite_is_refused(tiny: ModelConfig, tmp_path) -> None:
    path = save_checkpoint(tmp_path / "ckpt", build_model(tiny))
    file = path / "transformer.safetensors"
    good = load_file(str(file))
    save_file({**good, "proj_out.bias": good["proj_out.bias"].to(torch.int64)}, str(file))
    with pytest.raises(CheckpointError, match=r"transformer\.safetensors: does not match the "
                       r"model: wrong-dtype tensor\(s\): proj_out.bias int64 \(expected "
                       r"floating point\)"):
        load_checkpoint(path)
    bad = good["proj_out.bias"].clone()
    bad[0] = float("nan")
    save_file({**good, "proj_out.bias": bad}, str(file))
    with pytest.raises(CheckpointError, match=r"non-finite \(NaN or inf\) tensor\(s\): proj_out.bias"):
        load_checkpoint(path)
    # another floating-point width loads, cast (a bfloat16 Wan folder, say)
    save_file({**good, "proj_out.bias": good["proj_out.bias"].half()}, str(file))
    assert load_checkpoint(path).transformer.proj_out.bias.dtype == torch.float32


def test_bad_config_is_a_checkpoint_error(tiny: ModelConfig, tmp_path) -> None:
    path = save_checkpoint(tmp_path / "ckpt", build_model(tiny))
    (path / "config.json").write_text('{"name": "x"}')
    with pytest.raises(CheckpointError, match=r"config\.json"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="not a checkpoint folder"):
        load_checkpoint(tmp_path / "nowhere")
    (path / "config.json").unlink()  # the file is named once, not once per wrapper
    with pytest.raises(CheckpointError) as missing:
        load_checkpoint(path)
    assert str(missing.value).count("config.json") == 1
    assert str(missing.value).endswith("cannot read the model config: No such file or directory")


def test_diffusers_format_folder_loads_with_silent_branches(tiny: ModelConfig, tmp_path) -> None:
    torch.manual_seed(0)
    stock = WanTransformer3DModel(**tiny.transformer.diffusers_kwargs()).eval()
    stock_vae = AutoencoderKLWan(**tiny.vae.diffusers_kwargs()).eval()
    stock.save_pretrained(tmp_path / "wan" / "transformer", safe_serialization=True)
    stock_vae.save_pretrained(tmp_path / "wan" / "vae", safe_serialization=True)
    parts = load_diffusers_wan(tmp_path / "wan", base=tiny)
    assert parts.config.transformer == tiny.transformer
    for m in parts.transformer.modules():
        if isinstance(m, PRoPEBranch):
            assert m.to_out.weight.abs().max() == 0
            assert m.to_q.weight.abs().max() > 0  # real (default) init, not left empty
    latents, timestep, text, actions, _ = tiny_inputs(tiny)
    with torch.no_grad():
        ref = stock(latents, timestep, text, return_dict=False)[0]
        out = parts.transformer(latents, timestep, text, actions, depth=True)
        video = torch.rand(1, 3, 5, 32, 32) * 2 - 1
        z_ref = stock_vae.encode(video).latent_dist.mode()
        z = parts.vae.vae.encode(video).latent_dist.mode()
    assert (out.sample - ref).abs().max().item() < 1e-5
    assert out.depth is not None
    torch.testing.assert_close(out.depth, out.sample, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(z, z_ref, atol=0, rtol=0)
    # a mismatching folder is reported by key
    bad = load_file(str(tmp_path / "wan" / "transformer" / "diffusion_pytorch_model.safetensors"))
    bad["proj_out.weight"] = torch.zeros(2, 2)
    save_file(bad, str(tmp_path / "wan" / "transformer" / "diffusion_pytorch_model.safetensors"))
    with pytest.raises(CheckpointError, match=r"mis-shaped tensor\(s\): proj_out.weight"):
        load_diffusers_wan(tmp_path / "wan", base=tiny)


def test_diffusers_format_folder_initialises_the_gripper_tokens(tiny: ModelConfig,
                                                                 tmp_path) -> None:
    import dataclasses

    from model.gripper_tokens import GripperTokenAttention

    torch.manual_seed(0)
    WanTransformer3DModel(**tiny.transformer.diffusers_kwargs()).save_pretrained(
        tmp_path / "wan" / "transformer", safe_serialization=True)
    AutoencoderKLWan(**tiny.vae.diffusers_kwargs()).save_pretrained(
        tmp_path / "wan" / "vae", safe_serialization=True)
    base = dataclasses.replace(tiny, action=dataclasses.replace(tiny.action, gripper_tokens=True))
    junk = [torch.full((1 << 16,), float("nan")) for _ in range(200)]  # fill the allocator
    del junk
    parts = load_diffusers_wan(tmp_path / "wan", base=base)
    modules = [m for m in parts.transformer.modules() if isinstance(m, GripperTokenAttention)]
    assert modules
    for m in modules:
        for name, p in m.named_parameters():
            assert bool(p.isfinite().all()), name
            assert float(p.abs().max()) < 2.0, name  # the constructor's init, not memory left over
        assert float(m.to_out.weight.abs().max()) == 0  # silent until trained
        assert float(m.arm.abs().max()) > 0
    latents, timestep, text, actions, _ = tiny_inputs(base)
    with torch.no_grad():
        out = parts.transformer(latents, timestep, text, actions, depth=True)
    assert bool(out.sample.isfinite().all())


def test_5b_preset_on_meta_has_the_expected_parameter_count() -> None:
    cfg = preset("wan2.2-ti2v-5b")
    with torch.device("meta"):
        ours = DreamXTransformer(cfg)
        stock = WanTransformer3DModel(**cfg.transformer.diffusers_kwargs())
    n_stock = sum(p.numel() for p in stock.parameters())
    trunk = sum(v.numel() for v in ours.pretrained_state_dict().values())
    branch = sum(p.numel() for n, p in ours.named_parameters()
                 if ".action_branch." in n and not n.startswith("depth."))
    depth = sum(p.numel() for n, p in ours.named_parameters() if n.startswith("depth."))
    assert n_stock == 4_999_787_712  # Wan2.2-TI2V-5B
    assert trunk == n_stock
    d = 3072  # 24 heads x 128; branch at full width: q, k, v, o + 2 q/k norms + gripper adapter
    per_block = 4 * (d * d + d) + 2 * d + (1 * 1536 + 1536)
    assert branch == 30 * per_block == 1_133_107_200
    block = sum(p.numel() for p in ours.blocks[0].parameters())
    assert depth == 2 * block + d * 48 * 4 + 48 * 4 + 2 * d
