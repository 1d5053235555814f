"""A model folder from a training checkpoint (teacher or distillation stage), without resuming.

The trainer exports `RUN/model` only after its last step. A run stopped earlier (or any kept
checkpoint `RUN/checkpoints/step-N`) holds the weights in training layout: `ema.safetensors`
(the EMA shadow of the trained module's parameters) and `weights.safetensors` (the live modules
under their resume prefixes). `export_training_checkpoint` writes the folder the trainer would
have written at that step: the parts the run started from (its `--init`, which the checkpoint
records, or the preset built from the run's seed when it started from scratch) with the
transformer's parameters replaced, and the run's horizon (`--frames`) where it set one.
Checkpoints of an older trainer record no `--init`: for them an unspecified init means the
preset.

VAE-stage checkpoints are refused: the trainer's VAE export also measures the latent mean and
standard deviation on training clips, which a checkpoint does not hold (`dreamx-phi model
with-vae` takes a VAE checkpoint's weights and keeps a folder's statistics).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Literal

import torch

from model.checkpoint import (
    ModelParts,
    build_model,
    check_state,
    load_checkpoint,
    read_safetensors,
    save_checkpoint,
)
from model.config import ModelConfig, preset
from model.errors import CheckpointError, ModelConfigError

__all__ = ["export_training_checkpoint"]

Weights = Literal["ema", "live"]

# Where the transformer's parameters sit in each file, per stage (see model.trainer:
# VelocityNet wraps the transformer; `_resumable_modules` names the live modules).
_PREFIX: dict[str, dict[Weights, str]] = {
    "teacher": {"ema": "transformer.", "live": "net.transformer."},
    "distill": {"ema": "transformer.", "live": "student.transformer."},
}


def _run_state(folder: Path) -> dict[str, Any]:
    """The checkpoint's state.json (step, run config, the run's init folder)."""
    file = folder / "state.json"
    if not file.is_file():
        raise CheckpointError(f"{folder}: not a training checkpoint (no state.json); expected "
                              "RUN/checkpoints/step-N")
    try:
        state = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{file}: unreadable ({exc})") from exc
    if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
        raise CheckpointError(f"{file}: no 'config' object; not written by the trainer")
    return state


def _stage_config(model: ModelConfig, run: dict[str, Any], folder: Path) -> ModelConfig:
    """``model`` with the sampler of the run's stage, as the trainer's own export records it."""
    from model.train_config import TrainConfig
    from model.trainer import exported_config

    try:
        train_config = TrainConfig.from_dict(run)
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{folder / 'state.json'}: its run config does not load ({exc})"
                              ) from exc
    return exported_config(model, train_config)


def export_training_checkpoint(folder: str | Path, out: str | Path, *,
                               init: str | Path | None = None, weights: Weights = "ema",
                               overwrite: bool = False) -> Path:
    """Write the model of training checkpoint ``folder`` to ``out``; returns ``out``.

    Args:
        folder: `RUN/checkpoints/step-N` (or `RUN`, meaning its latest checkpoint).
        out: model folder to write (atomically).
        init: the model folder the run started from; None takes the one the checkpoint records
            (None there: the preset rebuilt from the run's seed, as the trainer does without
            `--init`). Give it when the recorded folder has moved.
        weights: "ema" (what the trainer exports) or "live" (the raw optimiser weights).
    """
    from model.train_errors import TrainingError
    from model.trainer import latest_checkpoint

    folder = Path(folder)
    try:
        latest = latest_checkpoint(folder)  # folder is a run: its newest checkpoint
    except TrainingError as exc:
        raise CheckpointError(str(exc)) from exc
    folder = latest or folder
    if weights not in ("ema", "live"):
        raise CheckpointError(f"weights = {weights!r}: expected 'ema' or 'live'")
    state = _run_state(folder)
    config: dict[str, Any] = state["config"]
    if init is None and state.get("init") is not None:
        init = Path(str(state["init"]))
        if not init.is_dir():
            raise CheckpointError(
                f"{folder}: the run started from --init {init}, which is not a folder any more; "
                "pass --init with that model folder (or a copy of it)")
    stage = config.get("stage")
    if stage not in _PREFIX:
        raise CheckpointError(
            f"{folder}: a {stage!r} checkpoint; only teacher and distill checkpoints export here "
            "(a VAE's latent statistics are measured on the training data: finish the run with "
            "--resume, or take its weights with `dreamx-phi model with-vae`)")
    parts: ModelParts
    if init is not None:
        parts = load_checkpoint(init)
    else:
        parts = build_model(preset(str(config.get("model"))), seed=_whole(config, "seed", folder))
    file = folder / ("ema.safetensors" if weights == "ema" else "weights.safetensors")
    if not file.is_file():
        raise CheckpointError(f"{file}: missing; the checkpoint is incomplete")
    prefix = _PREFIX[str(stage)][weights]
    tensors = {k[len(prefix):]: v for k, v in read_safetensors(file).items()
               if k.startswith(prefix)}
    transformer = parts.transformer
    expected = dict(transformer.named_parameters())
    check_state({k: p.detach() for k, p in expected.items()}, tensors,
                f"{file} (as the transformer of {init or config.get('model')})")
    with torch.no_grad():
        for k, p in expected.items():
            p.copy_(tensors[k].to(p.dtype))
    model_config = _stage_config(parts.config, config, folder)
    horizon = _whole(config, "max_frames", folder)  # the run's --frames (older runs: absent, 0)
    if horizon and horizon != model_config.max_frames:
        model_config = dataclasses.replace(model_config, max_frames=horizon)
    if isinstance(state.get("trained_on"), dict):  # how the run read its clips (newer runs)
        try:  # through from_dict: the same key checks and list-to-tuple as config.json's
            model_config = ModelConfig.from_dict({**model_config.to_dict(),
                                                  "trained_on": state["trained_on"]})
        except ModelConfigError as exc:
            raise CheckpointError(f"{folder / 'state.json'}: trained_on: {exc}") from exc
    return save_checkpoint(out, dataclasses.replace(parts, config=model_config,
                                                    transformer=transformer),
                           overwrite=overwrite)


def _whole(config: dict[str, object], key: str, folder: Path) -> int:
    """``config[key]`` of a run's state.json as an int (0 when absent); a CheckpointError naming
    the file and key when it is not a whole number."""
    value = config.get(key, 0)
    if isinstance(value, bool) or not isinstance(value, int):
        raise CheckpointError(f"{folder}: state.json config {key}={value!r}; expected a whole "
                              "number (a damaged checkpoint? resume from an earlier one)")
    return value
