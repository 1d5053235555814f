"""`dreamx-phi train`: the command end to end on synthetic clips, and its error messages."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from dreamx_phi_ros.cli import main


def test_train_teacher_then_distill_from_the_command_line(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    torch.set_num_threads(1)
    base = ["--dataset", "synthetic:3", "--config", "tiny", "--no-progress"]
    assert main(["train", "teacher", *base, "--out", str(tmp_path / "t"), "--steps", "2"]) == 0
    assert (tmp_path / "t" / "model" / "transformer.safetensors").exists()
    assert main(["train", "distill", *base, "--out", str(tmp_path / "s"), "--steps", "1",
                 "--init", str(tmp_path / "t" / "model")]) == 0
    assert (tmp_path / "s" / "model" / "transformer.safetensors").exists()
    out = capsys.readouterr().out
    assert "train teacher: steps 0->2 of 2" in out
    assert "train distill: steps 0->1 of 1" in out
    # Each export records the sampler its stage trained for.
    from model.config import ModelConfig

    teacher = ModelConfig.load_json(tmp_path / "t" / "model" / "config.json").sampler
    student = ModelConfig.load_json(tmp_path / "s" / "model" / "config.json").sampler
    assert teacher.kind == "teacher"
    assert (student.kind, student.student_timesteps, student.student_shift) == (
        "student", (1000, 750, 500, 250), 5.0)


def test_train_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "teacher", "--dataset", str(tmp_path), "--config", "tiny",
                 "--out", str(tmp_path / "o")]) == 2
    assert "no meta/info.json" in capsys.readouterr().err
    assert main(["train", "distill", "--dataset", "synthetic:2", "--config", "tiny",
                 "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "needs --init" in capsys.readouterr().err
    assert main(["train", "teacher", "--dataset", "synthetic:x", "--config", "tiny",
                 "--out", str(tmp_path / "o")]) == 2
    assert "expected synthetic:N" in capsys.readouterr().err


def test_command_line_overrides_reach_the_saved_run_config(tmp_path: Path) -> None:
    import json

    torch.set_num_threads(1)
    assert main(["train", "vae", "--dataset", "synthetic:2", "--config", "tiny", "--no-progress",
                 "--out", str(tmp_path / "v"), "--steps", "1", "--vae-frames", "5",
                 "--warmup-steps", "3", "--ema-decay", "0.5", "--lr", "1e-3",
                 "--jepa-weight", "0"]) == 0
    saved = json.loads((tmp_path / "v" / "run.json").read_text())["train"]
    assert saved["vae_frames"] == 5
    assert (saved["optim"]["warmup_steps"], saved["optim"]["ema_decay"],
            saved["optim"]["lr"]) == (3, 0.5, 1e-3)
    assert saved["jepa"]["weight"] == 0
    assert main(["train", "vae", "--dataset", "synthetic:2", "--config", "tiny", "--no-progress",
                 "--out", str(tmp_path / "w"), "--vae-frames", "4"]) == 2


def test_real_guidance_option_sets_the_distillation_config() -> None:
    import argparse

    from dreamx_phi_ros.train import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["distill", "--dataset", "synthetic:2", "--config", "tiny",
                              "--out", "unused", "--real-guidance", "2.5"])
    assert config_from_args(args).distill.real_guidance == 2.5
    args = parser.parse_args(["distill", "--dataset", "synthetic:2", "--config", "tiny",
                              "--out", "unused"])
    assert config_from_args(args).distill.real_guidance == 1.0


def test_lambda_mask_option_sets_the_eq7_weight_and_is_validated() -> None:
    import argparse

    from dreamx_phi_ros.train import add_arguments, config_from_args
    from model.train_errors import TrainingConfigError

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["teacher", "--dataset", "synthetic:2", "--config", "tiny", "--out", "unused"]
    assert config_from_args(parser.parse_args(base)).fm.lambda_mask == 3.0
    assert config_from_args(parser.parse_args([*base, "--lambda-mask", "30"])).fm.lambda_mask == 30
    with pytest.raises(TrainingConfigError, match="lambda_mask = 0.5"):
        config_from_args(parser.parse_args([*base, "--lambda-mask", "0.5"]))


def test_frames_trains_a_longer_window_and_the_exports_keep_it(tmp_path: Path) -> None:
    import json

    from model.config import ModelConfig, preset
    from model.export import export_training_checkpoint
    from model.train_errors import TrainingConfigError
    from model.trainer import recipe

    torch.set_num_threads(1)
    longer = preset("tiny").max_frames + 4
    base = ["--dataset", "synthetic:3", "--config", "tiny", "--no-progress"]
    assert main(["train", "teacher", *base, "--out", str(tmp_path / "t"), "--steps", "2",
                 "--checkpoint-every", "1", "--frames", str(longer)]) == 0
    assert ModelConfig.load_json(tmp_path / "t" / "model" / "config.json").max_frames == longer
    export_training_checkpoint(tmp_path / "t", tmp_path / "t_export")
    assert ModelConfig.load_json(tmp_path / "t_export" / "config.json").max_frames == longer
    # distillation from it takes the init's horizon without --frames
    assert main(["train", "distill", *base, "--out", str(tmp_path / "s"), "--steps", "1",
                 "--init", str(tmp_path / "t" / "model")]) == 0
    assert ModelConfig.load_json(tmp_path / "s" / "model" / "config.json").max_frames == longer
    saved = json.loads((tmp_path / "s" / "run.json").read_text())["model"]
    assert saved["max_frames"] == longer
    # ... and its clips: latent frames 1 + (T - 1) / 4 of T = `longer` frames, not of the preset's
    from safetensors import safe_open

    (cache,) = (tmp_path / "s" / "cache").glob("*.safetensors")
    with safe_open(str(cache), "pt") as f:
        assert f.get_slice("latents").get_shape()[2] == 1 + (longer - 1) // 4
    with pytest.raises(TrainingConfigError, match="max_frames = 12"):
        recipe("teacher", "tiny", max_frames=12)
    with pytest.raises(TrainingConfigError, match="max_frames = 1;"):
        recipe("teacher", "tiny", max_frames=1)


def test_clips_longer_than_the_model_window_are_refused(tmp_path: Path) -> None:
    from model.config import preset
    from model.data import SyntheticClips
    from model.train_errors import TrainingError
    from model.trainer import recipe, train

    torch.set_num_threads(1)
    mc = preset("tiny")
    clips = SyntheticClips(2, frames=mc.max_frames + 4, height=mc.height, width=mc.width)
    with pytest.raises(TrainingError, match=f"predicts at most max_frames = {mc.max_frames}"):
        train(recipe("teacher", "tiny", steps=1), clips, tmp_path / "u", show_progress=False)


def test_pair_options_set_the_paired_term_and_are_validated() -> None:
    import argparse

    from dreamx_phi_ros.train import add_arguments, config_from_args
    from model.train_errors import TrainingConfigError

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["teacher", "--dataset", "synthetic:2", "--config", "tiny", "--out", "unused",
            "--batch-size", "4"]
    default = config_from_args(parser.parse_args(base))
    assert (default.pairs, default.fm.pair_weight) == (0, 0.0)
    config = config_from_args(parser.parse_args([*base, "--pairs", "2", "--pair-weight", "3"]))
    assert (config.pairs, config.fm.pair_weight) == (2, 3.0)
    with pytest.raises(TrainingConfigError, match="pairs = 3"):
        config_from_args(parser.parse_args([*base, "--pairs", "3"]))


def test_start_keys_group_the_bags_of_one_seed() -> None:
    from dreamx_phi_ros.sim.dataset import episode_name
    from dreamx_phi_ros.train import start_key

    a = start_key(f"/d/{episode_name('transfer_cube', 'clean', 10800, 'early_close')}/", 0.0, 8)
    b = start_key(episode_name("transfer_cube", "clean", 10800, "no_receive", switched=True), 0, 8)
    assert a == b == "transfer_cube_clean_seed10800@0.000@8"
    assert start_key(episode_name("transfer_cube", "clean", 10800, "scripted"), 0.0, 16) != a
    assert start_key(episode_name("transfer_cube", "randomised", 10800, "scripted"), 0, 8) != a
    assert start_key(episode_name("insertion", "clean", 10800, "scripted"), 0.0, 8) != a
    assert start_key("/bags/run_2026_12_01", 0.0, 8) is None


def test_episode_kind_reads_the_plan_kind_from_a_bag_name() -> None:
    from dreamx_phi_ros.sim.dataset import episode_name
    from dreamx_phi_ros.train import episode_kind

    for kind in ("scripted", "early_close", "late_close", "no_receive", "grasp_offset"):
        assert episode_kind(f"/d/{episode_name('insertion', 'randomised', 10801, kind)}") == kind
        assert episode_kind(episode_name("transfer_cube", "clean", 10800, kind,
                                         switched=True)) == kind
    assert episode_kind("/bags/run_2026_12_01") is None


def test_resume_reads_its_clips_for_the_init_the_run_recorded(tmp_path: Path) -> None:
    import argparse

    from dreamx_phi_ros.train import add_arguments, clip_frames, run_init
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    torch.set_num_threads(1)
    tiny = preset("tiny")
    longer = dataclasses.replace(tiny, max_frames=tiny.max_frames + 4)
    init = save_checkpoint(tmp_path / "init", build_model(longer, seed=0))
    base = ["teacher", "--dataset", "synthetic:2", "--config", "tiny", "--no-progress",
            "--out", str(tmp_path / "run")]
    assert main(["train", *base, "--steps", "1", "--init", str(init)]) == 0
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([*base, "--steps", "2", "--resume"])
    assert run_init(args) == init.resolve()
    assert clip_frames(args, tiny.max_frames, run_init(args)) == longer.max_frames
    assert main(["train", *base, "--steps", "2", "--resume"]) == 0
