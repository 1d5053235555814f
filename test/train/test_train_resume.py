"""Run folders and resume: one run per folder, the saved settings and init kept, checkpoints
pruned around the newest, the log without repeated steps."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from train_helpers import quiet as _quiet
from train_helpers import tiny_clips as _clips

from model.data import SyntheticClips
from model.train_errors import CheckpointError
from model.trainer import TrainConfig, recipe, train

pytestmark = pytest.mark.usefixtures("one_thread")


def _stopped(out: Path, config: TrainConfig, init: Path | None = None) -> None:
    """A run of ``config`` into ``out`` stopped after its step-1 checkpoint."""
    train(config, _clips(), out, init=init, stop_after=1, show_progress=False, log=_quiet)


def test_a_new_run_into_a_run_folder_is_refused(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=1)
    train(cfg, _clips(), tmp_path, show_progress=False, log=_quiet)
    with pytest.raises(CheckpointError, match=(
            f"^{tmp_path} already holds a run .*: pass --resume to continue it, or give another "
            "--out for a new run$")):
        train(cfg, _clips(), tmp_path, show_progress=False, log=_quiet)
    # A folder holding only a latent cache is no run: a new run starts there on the cache.
    (tmp_path / "run.json").unlink()
    for folder in sorted((tmp_path / "checkpoints").iterdir(), reverse=True):
        if folder.is_dir():
            for file in folder.iterdir():
                file.unlink()
            folder.rmdir()
        else:
            folder.unlink()
    assert train(cfg, _clips(), tmp_path, show_progress=False, log=_quiet).cache_hit


def test_the_command_line_names_the_folder_and_the_ways_out(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    args = ["train", "teacher", "--dataset", "synthetic:2", "--config", "tiny", "--steps", "1",
            "--out", str(tmp_path), "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(tmp_path) in err
    assert "--resume" in err
    assert "another --out" in err


def test_pruning_keeps_the_checkpoint_just_written(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=2, checkpoint_every=1, keep_checkpoints=1)
    _stopped(tmp_path, cfg)
    # A checkpoint of a later step from another course of the run (written, then the run was
    # stopped before `latest` named it) sorts after the one the resumed run writes.
    (tmp_path / "checkpoints" / "step-0000009").mkdir()
    result = train(cfg, _clips(), tmp_path, resume=True, show_progress=False, log=_quiet)
    assert result.steps_done == 2
    kept = sorted(p.name for p in (tmp_path / "checkpoints").iterdir() if p.is_dir())
    assert kept == ["step-0000002"]
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == "step-0000002"


def test_resume_starts_from_the_recorded_init(tmp_path: Path) -> None:
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    init = save_checkpoint(tmp_path / "init", build_model(preset("tiny"), seed=3))
    cfg = recipe("teacher", "tiny", steps=2, checkpoint_every=1)
    _stopped(tmp_path / "run", cfg, init=init)
    said: list[str] = []
    rest = train(cfg, _clips(), tmp_path / "run", resume=True, show_progress=False,
                 log=said.append)
    assert rest.start_step == 1
    assert rest.cache_hit  # the init's VAE encodes the clips, as in the stopped run
    full = train(cfg, _clips(), tmp_path / "full", init=init, show_progress=False, log=_quiet)
    assert rest.losses == full.losses[1:]
    a = load_file(str(init / "vae.safetensors"))
    b = load_file(str(tmp_path / "run" / "model" / "vae.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_another_init(tmp_path: Path) -> None:
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    init = save_checkpoint(tmp_path / "init", build_model(preset("tiny"), seed=3))
    other = save_checkpoint(tmp_path / "other", build_model(preset("tiny"), seed=4))
    cfg = recipe("teacher", "tiny", steps=2, checkpoint_every=1)
    _stopped(tmp_path / "run", cfg, init=init)
    _stopped(tmp_path / "scratch", cfg)
    with pytest.raises(CheckpointError, match=(
            rf"step-0000001/state\.json: saved with --init {init}, this run gives --init "
            rf"{other}; resume with the saved one")):
        train(cfg, _clips(), tmp_path / "run", init=other, resume=True, show_progress=False,
              log=_quiet)
    with pytest.raises(CheckpointError, match=(
            rf"saved with no --init \(the 'tiny' preset, seed 0\), this run gives --init {init}")):
        train(cfg, _clips(), tmp_path / "scratch", init=init, resume=True, show_progress=False,
              log=_quiet)
    # A recorded init that has gone is named; a copy of it may be given instead.
    moved = init.rename(tmp_path / "moved")
    with pytest.raises(CheckpointError, match=rf"--init {init}, which is not a folder any more"):
        train(cfg, _clips(), tmp_path / "run", resume=True, show_progress=False, log=_quiet)
    rest = train(cfg, _clips(), tmp_path / "run", init=moved, resume=True, show_progress=False,
                 log=_quiet)
    assert rest.start_step == 1


def test_resume_refuses_a_setting_that_changes_the_run(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=3, checkpoint_every=1)
    _stopped(tmp_path, cfg)
    jepa = dataclasses.replace(cfg, jepa=dataclasses.replace(cfg.jepa, weight=0.0))
    changed: list[tuple[TrainConfig, SyntheticClips, str]] = [
        (dataclasses.replace(cfg, seed=1), _clips(), "saved with seed = 0, this run has 1"),
        (dataclasses.replace(cfg, batch_size=1), _clips(),
         "saved with batch_size = 2, this run has 1"),
        (recipe("teacher", "sim-small", steps=3), _clips(),
         "saved with model = 'tiny', this run has 'sim-small'"),
        (recipe("vae", "tiny", steps=3), _clips(),
         "saved with stage = 'teacher', this run has 'vae'"),
        (jepa, _clips(), "saved with jepa.weight = 0.05, this run has 0.0"),
        (dataclasses.replace(cfg, fm=dataclasses.replace(cfg.fm, lambda_mask=5.0)), _clips(),
         r"saved with fm = FlowMatchingConfig\(.*lambda_mask=3.0.*\), this run has"),
        (dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, weight_decay=0.01)),
         _clips(), "saved with optim.weight_decay = 0.0, this run has 0.01"),
        (dataclasses.replace(cfg, depth_max_m=3.0), _clips(),
         "saved with depth_max_m = 2.0, this run has 3.0"),
        (cfg, _clips(4), "saved with a dataset of 3 clips .* this run reads 4 clips"),
        (cfg, SyntheticClips(3, frames=9, height=32, width=32, seed=1),
         r"saved with a dataset of 3 clips \(key \w+\), this run reads 3 clips \(key \w+\)"),
    ]
    for config, clips, message in changed:
        with pytest.raises(CheckpointError, match=rf"step-0000001/state\.json: {message}"):
            train(config, clips, tmp_path, resume=True, show_progress=False, log=_quiet)
    # Nothing was started: the cache was not rebuilt for any of them.
    assert len(list((tmp_path / "cache").glob("latents-*.safetensors"))) == 1
    # What a resume may change, it may: more steps, say.
    more = train(dataclasses.replace(cfg, steps=4), _clips(), tmp_path, resume=True,
                 show_progress=False, log=_quiet)
    assert more.start_step == 1


def test_a_checkpoint_past_the_steps_or_with_a_damaged_file_is_refused(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=3, checkpoint_every=1)
    train(cfg, _clips(), tmp_path, stop_after=2, show_progress=False, log=_quiet)
    with pytest.raises(CheckpointError, match=r"step-0000002 is at step 2, past steps = 1: pass "
                                              r"--steps 2 or more"):
        train(dataclasses.replace(cfg, steps=1), _clips(), tmp_path, resume=True,
              show_progress=False, log=_quiet)
    weights = tmp_path / "checkpoints" / "step-0000002" / "ema.safetensors"
    weights.write_bytes(weights.read_bytes()[:64])  # a file cut short
    with pytest.raises(CheckpointError, match=r"step-0000002: a file is missing or damaged "
                                              r"\(SafetensorError: .*write its folder name into"):
        train(cfg, _clips(), tmp_path, resume=True, show_progress=False, log=_quiet)
    assert not (tmp_path / "model").exists()


def test_a_checkpoint_that_does_not_fit_the_model_is_named(tmp_path: Path) -> None:
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    cfg = recipe("teacher", "tiny", steps=2, checkpoint_every=1)
    _stopped(tmp_path / "run", cfg)
    # As an older trainer wrote it: no record of the init or the data, so nothing is compared
    # up front, and the weights themselves do not fit a model with gripper tokens.
    state_file = tmp_path / "run" / "checkpoints" / "step-0000001" / "state.json"
    state = json.loads(state_file.read_text())
    del state["init"], state["data"]
    state_file.write_text(json.dumps(state))
    tiny = preset("tiny")
    tokens = save_checkpoint(tmp_path / "tokens", build_model(dataclasses.replace(
        tiny, action=dataclasses.replace(tiny.action, gripper_tokens=True)), seed=0))
    with pytest.raises(CheckpointError, match=(
            r"step-0000001/weights\.safetensors: its 'net' weights do not fit this run's model "
            r"\(missing \['transformer\.blocks\.0\.gripper_tokens\.")):
        train(cfg, _clips(), tmp_path / "run", init=tokens, resume=True, show_progress=False,
              log=_quiet)


def test_resume_drops_the_log_lines_past_the_checkpoint(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=4, checkpoint_every=2, log_every=1)
    train(cfg, _clips(), tmp_path, stop_after=3, show_progress=False, log=_quiet)
    # Stopped after logging step 3 but before its checkpoint, in the middle of a line.
    checkpoints = tmp_path / "checkpoints"
    for file in (checkpoints / "step-0000003").iterdir():
        file.unlink()
    (checkpoints / "step-0000003").rmdir()
    (checkpoints / "latest").write_text("step-0000002")
    with (tmp_path / "log.jsonl").open("a") as fh:
        fh.write('{"step": 4, "lo')
    rest = train(cfg, _clips(), tmp_path, resume=True, show_progress=False, log=_quiet)
    assert rest.start_step == 2
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [1, 2, 3, 4]


def test_a_checkpoint_of_another_number_of_processes_is_refused(tmp_path: Path) -> None:
    cfg = recipe("teacher", "tiny", steps=3, checkpoint_every=1)
    _stopped(tmp_path, cfg)
    state_file = tmp_path / "checkpoints" / "step-0000001" / "state.json"
    state = json.loads(state_file.read_text())
    assert state["world_size"] == 1
    state["world_size"] = 2  # as a run under torchrun with two processes saves it
    state_file.write_text(json.dumps(state))
    with pytest.raises(CheckpointError, match=r"saved by a run of 2 process\(es\), this run has 1"):
        train(cfg, _clips(), tmp_path, resume=True, show_progress=False, log=_quiet)
