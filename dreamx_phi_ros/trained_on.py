"""Read a tool's inputs as the model's training clips were read (`ModelConfig.trained_on`).

`dreamx-phi eval`, `score`, `demo` and the benches default `--camera` (and `--plan-poses` where
they take it) to what the checkpoint records. A model that records nothing (a preset, a checkpoint
from before the record) keeps the tools' earlier defaults, `angle` and `state`, which is how every
such model here was trained. Naming another value than the recorded one is allowed, since
measuring a model on a view it never saw is an experiment, but it is warned about on stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal, cast

from dreamx_phi_ros.errors import DreamXError
from model.config import ModelConfig, TrainedOnConfig
from model.errors import ModelConfigError

__all__ = ["FALLBACK_CAMERA", "FALLBACK_PLAN_POSES", "TrainedOnError", "camera_for",
           "camera_of", "plan_poses_for", "plan_poses_of", "read_trained_on"]

FALLBACK_CAMERA = "angle"
"""The camera of a model that records none: the view every such model here was trained on."""
FALLBACK_PLAN_POSES: Literal["state"] = "state"
"""The plan poses of a model that records none: the measured ones, as those were trained."""


class TrainedOnError(DreamXError):
    """The checkpoint's record cannot be read, or it does not name one camera to use."""


def read_trained_on(checkpoint: Path) -> TrainedOnConfig:
    """The record in ``checkpoint/config.json``; empty where there is no such file (the model
    loader then reports what is missing)."""
    file = Path(checkpoint) / "config.json"
    if not file.is_file():
        return TrainedOnConfig()
    try:
        return ModelConfig.load_json(file).trained_on
    except ModelConfigError as exc:
        raise TrainedOnError(str(exc)) from exc


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def camera_for(trained_on: TrainedOnConfig, requested: str | None, *, model: str) -> str:
    """The camera a one-camera tool reads: ``requested``, else the model's only camera, else
    `FALLBACK_CAMERA`. A requested camera the model was not trained on is warned about."""
    recorded = trained_on.cameras
    if requested is None:
        if len(recorded) > 1:
            raise TrainedOnError(
                f"{model} was trained on the views {list(recorded)} side by side; this tool reads "
                "one camera: pass --camera")
        return recorded[0] if recorded else FALLBACK_CAMERA
    if recorded and requested not in recorded:
        _warn(f"--camera {requested}: {model} was trained on {list(recorded)}; its predictions "
              "from another view are outside what it learnt")
    return requested


def plan_poses_for(trained_on: TrainedOnConfig, requested: str | None, *,
                   model: str) -> Literal["state", "action"]:
    """Where clips' plan poses come from: ``requested``, else as the model was trained, else
    `FALLBACK_PLAN_POSES`. A requested convention other than the recorded one is warned about."""
    recorded = trained_on.plan_poses
    if requested is None:
        return recorded or FALLBACK_PLAN_POSES
    if requested not in ("state", "action"):
        raise TrainedOnError(f"--plan-poses {requested}: expected 'state' or 'action'")
    if recorded and requested != recorded:
        _warn(f"--plan-poses {requested}: {model} was trained on plan poses read as "
              f"{recorded!r}")
    return cast(Literal["state", "action"], requested)


def camera_of(checkpoint: Path, requested: str | None) -> str:
    """`camera_for` with the record of the checkpoint folder ``checkpoint``."""
    return camera_for(read_trained_on(checkpoint), requested, model=str(checkpoint))


def plan_poses_of(checkpoint: Path, requested: str | None) -> Literal["state", "action"]:
    """`plan_poses_for` with the record of the checkpoint folder ``checkpoint``."""
    return plan_poses_for(read_trained_on(checkpoint), requested, model=str(checkpoint))
