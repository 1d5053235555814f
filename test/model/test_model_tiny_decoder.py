"""The tiny decoder: its shapes and causality, fitting and resuming, the checkpoint folder, the
Predictor's `decoder` option and the `dreamx-phi tiny-decoder` command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import random_poses

from dreamx_phi_ros import cli
from model.checkpoint import build_model, save_checkpoint
from model.config import ModelConfig
from model.data import SyntheticClips
from model.errors import CheckpointError, ModelConfigError, ModelInputError
from model.predictor import Predictor
from model.tiny_decoder import (
    TinyDecoder,
    TinyDecoderConfig,
    load_tiny_decoder,
    save_tiny_decoder,
    vae_fingerprint,
)
from model.tiny_decoder_train import TinyDecoderTrainConfig, fit_tiny_decoder, lr_factor

SMALL = TinyDecoderTrainConfig(steps=6, batch_size=2, lr=3e-3, warmup_steps=1, decay_steps=2,
                               checkpoint_every=3, log_every=3, channels=(8, 8, 4))


def test_frames_and_size_are_the_vaes_and_decoding_is_causal() -> None:
    torch.manual_seed(0)
    decoder = TinyDecoder(TinyDecoderConfig(z_dim=4, channels=(8, 6, 4))).eval()
    z = torch.randn(2, 4, 3, 4, 5)
    with torch.no_grad():
        video = decoder(z)
        assert video.shape == (2, 3, 9, 32, 40)  # 4 (F - 1) + 1 frames, 8x the latent size
        later = z.clone()
        later[:, :, 2] += 1.0  # the last latent frame holds frames 5..8
        changed = decoder(later)
    torch.testing.assert_close(changed[:, :, :5], video[:, :, :5])
    assert not torch.allclose(changed[:, :, 5:], video[:, :, 5:])
    with pytest.raises(ValueError, match=r"expected \(B, 4, F, h, w\)"):
        decoder(torch.randn(1, 5, 2, 4, 4))


def test_config_names_what_is_wrong() -> None:
    with pytest.raises(ModelConfigError, match="channels"):
        TinyDecoderConfig(channels=(8, 0, 4))
    with pytest.raises(ModelConfigError, match="4x temporal, 8x spatial"):
        TinyDecoderConfig(spatial_factor=16)
    with pytest.raises(ModelConfigError, match="unknown keys"):
        TinyDecoderConfig.from_dict({"z_dim": 4, "width": 3})
    with pytest.raises(ModelConfigError, match="decay_steps"):
        TinyDecoderTrainConfig(steps=10, warmup_steps=0, decay_steps=11)
    assert TinyDecoderConfig.from_dict(TinyDecoderConfig(z_dim=4).to_dict()) == \
        TinyDecoderConfig(z_dim=4)
    c = TinyDecoderTrainConfig(steps=10, warmup_steps=2, decay_steps=4)
    assert [round(lr_factor(s, c), 3) for s in range(10)] == [0.5, 1, 1, 1, 1, 1, 1, 0.75, 0.5,
                                                              0.25]


@pytest.fixture
def checkpoint(tmp_path: Path, tiny: ModelConfig) -> Path:
    return save_checkpoint(tmp_path / "ckpt", build_model(tiny, seed=0))


def test_fit_lowers_the_error_against_the_full_decoder(tmp_path: Path, checkpoint: Path) -> None:
    config = TinyDecoderTrainConfig(**{**SMALL.__dict__, "steps": 40, "log_every": 10,
                                       "checkpoint_every": 40, "decay_steps": 10})
    fit_tiny_decoder(checkpoint, SyntheticClips(3, frames=9), tmp_path / "run", config,
                     log=lambda _: None)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["mse"] < 0.8 * log[0]["mse"]
    assert log[-1]["psnr_vs_target"] > log[0]["psnr_vs_target"]


def test_fit_figures_and_a_resumed_run_equals_an_unbroken_one(
        tmp_path: Path, checkpoint: Path) -> None:
    clips = SyntheticClips(6, frames=9)
    whole, figures = fit_tiny_decoder(checkpoint, clips, tmp_path / "a", SMALL, held_out=1,
                                      log=lambda _: None)
    log = [json.loads(line) for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in log] == [3, 6]
    assert figures["clips"] == {"train": 5, "held_out": 1}
    assert figures["train"] > 0
    assert figures["held_out"] is not None
    assert whole.config.vae_sha256 == vae_fingerprint(checkpoint)

    fit_tiny_decoder(checkpoint, clips, tmp_path / "b", SMALL, held_out=1, log=lambda _: None)
    # as if the run had stopped after its step-3 checkpoint: point `latest` back at it
    ckpts = tmp_path / "b" / "checkpoints"
    (ckpts / "latest").write_text("step-0000003")
    messages: list[str] = []
    resumed, _ = fit_tiny_decoder(checkpoint, clips, tmp_path / "b", SMALL, held_out=1,
                                  resume=True, log=messages.append)
    assert any("resumed" in m and "step 3" in m for m in messages)
    for (k, v), w in zip(resumed.state_dict().items(), whole.state_dict().values(), strict=True):
        torch.testing.assert_close(v, w, msg=k)
    with pytest.raises(CheckpointError, match="not empty"):
        fit_tiny_decoder(checkpoint, clips, tmp_path / "b", SMALL, held_out=1)
    other = TinyDecoderTrainConfig(**{**SMALL.__dict__, "lr": 1e-2})
    with pytest.raises(CheckpointError, match=r"trained with lr = 0.003; resume with the same"):
        fit_tiny_decoder(checkpoint, clips, tmp_path / "b", other, held_out=1, resume=True)
    # a longer schedule continues the run from its last checkpoint
    longer = TinyDecoderTrainConfig(**{**SMALL.__dict__, "steps": 9})
    messages.clear()
    fit_tiny_decoder(checkpoint, clips, tmp_path / "b", longer, held_out=1, resume=True,
                     log=messages.append)
    assert any("step 6" in m for m in messages)
    assert (ckpts / "latest").read_text() == "step-0000009"
    shorter = TinyDecoderTrainConfig(**{**SMALL.__dict__, "steps": 4, "decay_steps": 1})
    with pytest.raises(CheckpointError, match="at step 9, past steps = 4"):
        fit_tiny_decoder(checkpoint, clips, tmp_path / "b", shorter, held_out=1, resume=True)


def test_a_checkpoint_from_before_the_target_option_resumes_as_a_full_decoder_fit(
        tmp_path: Path, checkpoint: Path) -> None:
    clips = SyntheticClips(6, frames=9)
    fit_tiny_decoder(checkpoint, clips, tmp_path / "run", SMALL, held_out=1, log=lambda _: None)
    state_file = tmp_path / "run" / "checkpoints" / "step-0000006" / "state.json"
    state = json.loads(state_file.read_text())
    del state["config"]["target"]  # as the first fits wrote it
    state_file.write_text(json.dumps(state))
    longer = TinyDecoderTrainConfig(**{**SMALL.__dict__, "steps": 9})
    messages: list[str] = []
    fit_tiny_decoder(checkpoint, clips, tmp_path / "run", longer, held_out=1, resume=True,
                     log=messages.append)
    assert any("resumed" in m and "step 6" in m for m in messages)
    frames = TinyDecoderTrainConfig(**{**SMALL.__dict__, "steps": 12, "target": "frames"})
    (tmp_path / "run" / "checkpoints" / "latest").write_text("step-0000006")
    with pytest.raises(CheckpointError, match="trained with target = full"):
        fit_tiny_decoder(checkpoint, clips, tmp_path / "run", frames, held_out=1, resume=True)


def test_a_checkpoint_keeps_its_tiny_decoder_for_its_own_vae_only(
        tmp_path: Path, checkpoint: Path, tiny: ModelConfig) -> None:
    decoder = TinyDecoder(TinyDecoderConfig(z_dim=4, channels=(8, 6, 4)))
    with pytest.raises(CheckpointError, match="names no VAE"):
        save_tiny_decoder(checkpoint, decoder)
    with pytest.raises(CheckpointError, match="no tiny decoder here") as missing:
        load_tiny_decoder(checkpoint)
    # the command the message names is the real one
    assert "fit one with `dreamx-phi tiny-decoder`" in str(missing.value)
    with pytest.raises(SystemExit) as usage:
        cli.main(["tiny-decoder", "--help"])
    assert usage.value.code == 0
    decoder.config = TinyDecoderConfig(z_dim=4, channels=(8, 6, 4),
                                       vae_sha256=vae_fingerprint(checkpoint))
    save_tiny_decoder(checkpoint, decoder)
    loaded = load_tiny_decoder(checkpoint)
    for k, v in decoder.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v)
    # the same folder with another VAE: the tiny decoder is refused, naming both
    other = save_checkpoint(tmp_path / "other", build_model(tiny, seed=1))
    (other / "tiny_decoder").mkdir()
    for f in (checkpoint / "tiny_decoder").iterdir():
        (other / "tiny_decoder" / f.name).write_bytes(f.read_bytes())
    with pytest.raises(CheckpointError, match="fitted to a VAE with SHA-256"):
        load_tiny_decoder(other)


def test_predictor_decodes_with_the_tiny_decoder_when_asked(tmp_path: Path,
                                                           checkpoint: Path) -> None:
    decoder, _ = fit_tiny_decoder(checkpoint, SyntheticClips(3, frames=9), tmp_path / "run",
                                  SMALL, log=lambda _: None)
    save_tiny_decoder(checkpoint, decoder)
    full = Predictor.from_checkpoint(checkpoint)
    fast = Predictor.from_checkpoint(checkpoint, decoder="tiny")
    assert full.tiny_decoder is None
    assert fast.tiny_decoder is not None
    rng = np.random.default_rng(0)
    T = full.max_frames
    frame = rng.integers(0, 256, (*full.image_size, 3), dtype=np.uint8)
    poses, grips = random_poses(rng, (2, 2, T)), rng.uniform(0, 1, size=(2, 2, T))
    a = full.predict_many(frame, "stack", poses, grips, seed=1)
    b = fast.predict_many(frame, "stack", poses, grips, seed=1)
    assert a.shape == b.shape == (2, T, *full.image_size, 3)
    assert not np.array_equal(a, b)
    with pytest.raises(ModelInputError, match="expected 'full' or 'tiny'"):
        Predictor.from_checkpoint(checkpoint, decoder="small")


def test_command_writes_the_checkpoint_with_a_fitted_tiny_decoder(
        tmp_path: Path, checkpoint: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    bags = Path(__file__).resolve().parents[2] / "bags"
    topics = tmp_path / "topics.yaml"
    topics.write_text("fps: 10\ncameras:\n  angle:\n    image: {topics: "
                      "[/observation/angle/image/compressed]}\n")
    assert main(["convert", str(bags / "transfer_cube_clean_seed0000"), "--out",
                 str(tmp_path / "ds"), "--config", str(topics), "--workers", "1"]) == 0
    out = tmp_path / "with_tiny"
    args = ["tiny-decoder", str(checkpoint), str(out), "--dataset", str(tmp_path / "ds"),
            "--run", str(tmp_path / "run"), "--cameras", "angle", "--clip-every", "16",
            "--held-out-clips", "1", "--steps", "4", "--warmup-steps", "1", "--decay-steps",
            "2", "--checkpoint-every", "2", "--channels", "8", "8", "4", "--no-progress"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert f"wrote {checkpoint} with a tiny decoder to {out}: PSNR against the full decoder" in (
        printed)
    assert "held-out clips" in printed
    assert "targets: 5/5 clips" in printed  # --no-progress still tells
    assert "step 4: mse " in printed
    # the copy keeps the checkpoint's files byte for byte, so its tiny decoder loads there
    for f in checkpoint.iterdir():
        assert (out / f.name).read_bytes() == f.read_bytes()
    assert load_tiny_decoder(out).config.channels == (8, 8, 4)
    fit = json.loads((out / "tiny_decoder" / "fit.json").read_text())
    assert fit["clips"]["held_out"] == 1
    assert fit["cameras"] == ["angle"]
    assert fit["init"] is None
    assert fit["object_weight"] == 0.0
    # from the tiny decoder just written; the object term needs masks, which this dataset lacks
    later = ["tiny-decoder", str(checkpoint), str(tmp_path / "later"), "--init", str(out),
             *args[3:5], "--run", str(tmp_path / "run_later"), *args[7:]]
    assert main([*later, "--object-weight", "1"]) == 2
    assert "no training clip has an object mask" in capsys.readouterr().err
    assert main([*later, "--overwrite", "--resume"]) == 0
    assert json.loads((tmp_path / "later" / "tiny_decoder" / "fit.json").read_text())[
        "init"] == str(out)
    assert main(args) == 2  # OUT exists, the run folder is not empty
    assert "exists: pass --overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--resume"]) == 0  # the run is at its end: nothing to do
    assert main(["tiny-decoder", str(checkpoint), str(out), "--dataset", str(tmp_path / "none"),
                 "--run", str(tmp_path / "r2")]) == 2
    assert "no meta/info.json there" in capsys.readouterr().err
    assert main(["tiny-decoder", str(checkpoint), str(checkpoint), "--dataset",
                 str(tmp_path / "ds"), "--run", str(tmp_path / "r3"), "--overwrite"]) == 2
    assert "is CHECKPOINT" in capsys.readouterr().err
    assert (checkpoint / "config.json").is_file()
    assert not (tmp_path / "r3").exists()  # refused before any work


def test_targets_are_the_full_decoders_drawing_or_the_true_frames(checkpoint: Path) -> None:
    from model.checkpoint import load_checkpoint
    from model.tiny_decoder_train import build_targets
    from model.vae import frames_to_video, video_to_frames

    vae = load_checkpoint(checkpoint).vae.eval()
    clips = SyntheticClips(2, frames=10)  # 10 frames: the first 9 (4n + 1) are used
    latents, true = build_targets(vae, clips, [0, 1], target="frames")
    _, drawn = build_targets(vae, clips, [0, 1], target="full")
    assert latents.shape[:3] == (2, 4, 3)
    np.testing.assert_array_equal(true[1].numpy(), clips[1].frames[:9])
    with torch.no_grad():
        want = video_to_frames(vae.decode(vae.encode(frames_to_video(clips[1].frames[:9])[None])))
    np.testing.assert_array_equal(drawn[1].numpy(), want[0])
    with pytest.raises(ModelConfigError, match="target = 'vae'"):
        TinyDecoderTrainConfig(target="vae")


def test_the_target_cache_is_reused_only_where_it_is_described(tmp_path: Path,
                                                               checkpoint: Path) -> None:
    clips = SyntheticClips(3, frames=9)
    built: list[int] = []
    config = TinyDecoderTrainConfig(**{**SMALL.__dict__, "steps": 2, "decay_steps": 1})
    fit_tiny_decoder(checkpoint, clips, tmp_path / "run", config, log=lambda _: None,
                     progress=built.append)
    assert len(built) == 3
    longer = TinyDecoderTrainConfig(**{**config.__dict__, "steps": 3})
    fit_tiny_decoder(checkpoint, clips, tmp_path / "run", longer, resume=True,
                     log=lambda _: None, progress=built.append)
    assert len(built) == 3  # the cache served
    (tmp_path / "run" / "targets.json").unlink()  # as if a build had stopped before its end
    longest = TinyDecoderTrainConfig(**{**config.__dict__, "steps": 4})
    fit_tiny_decoder(checkpoint, clips, tmp_path / "run", longest, resume=True,
                     log=lambda _: None, progress=built.append)
    assert len(built) == 6  # built again


def test_the_object_term_is_the_error_over_the_grown_masks_pixels() -> None:
    from model.tiny_decoder_train import _object_mse

    pred, target = torch.zeros(1, 3, 2, 8, 8), torch.zeros(1, 3, 2, 8, 8)
    masks = torch.zeros(1, 2, 8, 8, dtype=torch.uint8)
    masks[0, 1, 4, 4] = 1  # one pixel; grown by 1, a 3x3 square of frame 1
    pred[0, :, 1, 3:6, 3:6] = 0.5  # wrong everywhere in that square ...
    pred[0, :, 0] = 1.0  # ... and, far more, outside every mask
    assert float(_object_mse(pred, target, masks, margin=1)) == pytest.approx(0.25)
    assert float(_object_mse(pred, target, masks, margin=0)) == pytest.approx(0.25)
    pred[0, :, 1, 3, 3] = 1.0  # a corner of the grown square only
    assert float(_object_mse(pred, target, masks, margin=1)) == pytest.approx((8 * 0.25 + 1) / 9)
    assert float(_object_mse(pred, target, masks, margin=0)) == pytest.approx(0.25)
    assert float(_object_mse(pred, target, torch.zeros_like(masks), margin=1)) == 0.0
    with pytest.raises(ModelConfigError, match="object_weight"):
        TinyDecoderTrainConfig(object_weight=-1.0)
    with pytest.raises(ModelConfigError, match="object_margin"):
        TinyDecoderTrainConfig(object_margin=-1)


def test_a_fit_starts_from_another_tiny_decoder_and_weighs_the_object(
        tmp_path: Path, checkpoint: Path) -> None:
    clips = SyntheticClips(4, frames=9)
    longer = TinyDecoderTrainConfig(**{**SMALL.__dict__, "steps": 30, "checkpoint_every": 30})
    first, _ = fit_tiny_decoder(checkpoint, clips, tmp_path / "a", longer, log=lambda _: None)
    logged = TinyDecoderTrainConfig(**{**SMALL.__dict__, "log_every": 1})

    def first_mse(run: Path) -> float:
        return json.loads((run / "log.jsonl").read_text().splitlines()[0])["mse"]

    fit_tiny_decoder(checkpoint, clips, tmp_path / "fresh", logged, log=lambda _: None)
    fit_tiny_decoder(checkpoint, clips, tmp_path / "init", logged, init=first, log=lambda _: None)
    assert first_mse(tmp_path / "init") < 0.8 * first_mse(tmp_path / "fresh")

    weighted = TinyDecoderTrainConfig(**{**logged.__dict__, "object_weight": 10.0})
    with_term, _ = fit_tiny_decoder(checkpoint, clips, tmp_path / "obj", weighted, init=first,
                                    log=lambda _: None)
    without, _ = fit_tiny_decoder(checkpoint, clips, tmp_path / "init2", logged, init=first,
                                  log=lambda _: None)
    assert any(not torch.equal(a, b) for a, b in zip(
        with_term.state_dict().values(), without.state_dict().values(), strict=True))
    entry = json.loads((tmp_path / "obj" / "log.jsonl").read_text().splitlines()[0])
    assert entry["mse"] == pytest.approx(first_mse(tmp_path / "init"))  # the frame's error alone
    assert entry["object_mse"] > 0
    assert json.loads((tmp_path / "obj" / "targets.json").read_text())["masks"] is True

    with pytest.raises(ModelConfigError, match="no training clip has an object mask"):
        fit_tiny_decoder(checkpoint, SyntheticClips(4, frames=9, with_mask=False),
                         tmp_path / "nomask", weighted, log=lambda _: None)
    wider = TinyDecoderTrainConfig(**{**SMALL.__dict__, "channels": (8, 8, 8)})
    with pytest.raises(CheckpointError, match="the same channels and VAE"):
        fit_tiny_decoder(checkpoint, clips, tmp_path / "wide", wider, init=first)
    # an option added later: a checkpoint written without it resumes as a fit without the term
    state_file = tmp_path / "init" / "checkpoints" / "step-0000006" / "state.json"
    state = json.loads(state_file.read_text())
    del state["config"]["object_weight"], state["config"]["object_margin"]
    state_file.write_text(json.dumps(state))
    messages: list[str] = []
    fit_tiny_decoder(checkpoint, clips, tmp_path / "init",
                     TinyDecoderTrainConfig(**{**logged.__dict__, "steps": 8}), resume=True,
                     init=first, log=messages.append)
    assert any("resumed" in m and "step 6" in m for m in messages)
    assert any("the initial tiny decoder is not used" in m for m in messages)


def test_the_new_copy_takes_the_place_of_the_old_one_only_once_it_is_renamed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    from dreamx_phi_ros.folders import replace_folder

    out, tmp = tmp_path / "out", tmp_path / ".out.partial"
    out.mkdir()
    (out / "a").write_text("old")
    tmp.mkdir()
    (tmp / "a").write_text("new")
    replace_folder(tmp, out)
    assert (out / "a").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    tmp.mkdir()
    real = os.replace

    def failing(src: Path, dst: Path) -> None:
        if Path(src) == tmp:
            raise OSError("no space left")
        real(src, dst)

    monkeypatch.setattr(os, "replace", failing)
    with pytest.raises(OSError, match="no space left"):
        replace_folder(tmp, out)
    assert (out / "a").read_text() == "new"  # the earlier copy is back in place
