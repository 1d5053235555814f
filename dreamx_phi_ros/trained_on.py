"""Read a tool's inputs as the model's training clips were read (`ModelConfig.trained_on`).

`dreamx-phi eval`, `score`, `demo` and the benches default `--camera` (and `--plan-poses` where
they take it) to what the checkpoint records, and `eval` and `score` warn when their inputs' frames
are not the model's frame period apart. A model that records nothing (a preset, a checkpoint from
before the record) keeps the tools' earlier defaults, `angle`, `state` and 0.1 s between frames,
which is how every such model here was trained. Naming another value than the recorded one is
allowed, since measuring a model on a view it never saw is an experiment, but it is warned about
on stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal, cast

from dreamx_phi_ros.errors import DreamXError
from model.config import ModelConfig, TrainedOnConfig
from model.errors import ModelConfigError

__all__ = ["FALLBACK_CAMERA", "FALLBACK_FRAME_PERIOD_S", "FALLBACK_PLAN_POSES", "TrainedOnError",
           "camera_for", "camera_of", "frame_period_for", "frame_period_matches", "plan_poses_for",
           "plan_poses_of", "read_trained_on", "trained_on_of", "warn_frame_period"]

FALLBACK_CAMERA = "angle"
"""The camera of a model that records none: the view every such model here was trained on."""
FALLBACK_PLAN_POSES: Literal["state"] = "state"
"""The plan poses of a model that records none: the measured ones, as those were trained."""
FALLBACK_FRAME_PERIOD_S = 0.1
"""The frame period of a model that records none: every such model here was trained at 10 fps."""
FRAME_PERIOD_TOLERANCE = 0.01
"""Relative difference under which two frame periods are the same (the node's plan tolerance)."""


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


def trained_on_of(predictor: object) -> TrainedOnConfig:
    """The record of a loaded predictor (``predictor.config.trained_on``); empty for one that
    has none (a test double), which the tools then take as every such model here was trained."""
    record = getattr(getattr(predictor, "config", None), "trained_on", None)
    return record if isinstance(record, TrainedOnConfig) else TrainedOnConfig()


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def camera_for(trained_on: TrainedOnConfig, requested: str | None, *, model: str) -> str:
    """The camera a one-camera tool reads: ``requested``, else the model's only camera, else
    `FALLBACK_CAMERA`. A requested camera the model was not trained on (neither one of its
    ``cameras`` nor of its ``mixed_cameras``) is warned about."""
    recorded = trained_on.cameras
    if requested is None:
        if len(recorded) > 1:
            raise TrainedOnError(
                f"{model} was trained on the views {list(recorded)} side by side; this tool reads "
                "one camera: pass --camera")
        return recorded[0] if recorded else FALLBACK_CAMERA
    trained = (*recorded, *trained_on.mixed_cameras)
    if recorded and requested not in trained:
        _warn(f"--camera {requested}: {model} was trained on {list(trained)}; its predictions "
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


def frame_period_for(trained_on: TrainedOnConfig) -> float:
    """Seconds between the frames the model predicts: as recorded, else
    `FALLBACK_FRAME_PERIOD_S`."""
    return trained_on.frame_period_s or FALLBACK_FRAME_PERIOD_S


def frame_period_matches(trained_on: TrainedOnConfig, period_s: float) -> bool:
    """Whether frames ``period_s`` apart are the model's (within `FRAME_PERIOD_TOLERANCE`)."""
    expected = frame_period_for(trained_on)
    return abs(period_s - expected) <= FRAME_PERIOD_TOLERANCE * expected


def warn_frame_period(trained_on: TrainedOnConfig, period_s: float, *, what: str,
                      model: str) -> bool:
    """Warn (and return True) when ``what``, whose frames are ``period_s`` apart, does not have
    the model's frame period: the model's frame k would then be read as another time."""
    if frame_period_matches(trained_on, period_s):
        return False
    expected = frame_period_for(trained_on)
    how = "" if trained_on.frame_period_s else " (it records none; every such model is 10 fps)"
    _warn(f"{what} has frames {period_s:g} s apart; {model} was trained on frames "
          f"{expected:g} s apart{how}, so its figures there are outside what it learnt")
    return True


def camera_of(checkpoint: Path, requested: str | None) -> str:
    """`camera_for` with the record of the checkpoint folder ``checkpoint``."""
    return camera_for(read_trained_on(checkpoint), requested, model=str(checkpoint))


def plan_poses_of(checkpoint: Path, requested: str | None) -> Literal["state", "action"]:
    """`plan_poses_for` with the record of the checkpoint folder ``checkpoint``."""
    return plan_poses_for(read_trained_on(checkpoint), requested, model=str(checkpoint))
