"""What `dreamx-phi eval` evaluates and how (`EvalConfig`), and its error."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from dreamx_phi_ros.errors import DreamXError

METHODS = ("student", "teacher", "copy", "blind", "vae")


class EvalError(DreamXError):
    """The evaluation cannot run with these inputs."""


@dataclass(frozen=True, kw_only=True, slots=True)
class EvalConfig:
    """What is evaluated and how."""

    clips: int = 8
    """Held-out clips for the frame-quality figures (spread evenly over the dataset's clips)."""
    clip_every: int = 32
    """Clips start at frames 0, N, 2N, ... of each held-out episode."""
    teacher_steps: int = 50
    """Euler steps of the teacher's rollouts."""
    seed: int = 0
    """Noise seed of every rollout (the same for all methods: common random numbers)."""
    camera: str = "angle"
    min_true_diff: float = 2.0
    """Grey levels (0-255): a candidate pair counts for faithfulness when its true futures differ
    by more than this (mean absolute difference over frames 1..T)."""
    lookalike_psnr: float = 30.0
    """dB: candidates whose true frame T is at least this close (PSNR) to the goal image are its
    look-alikes for the plan-choice diagnostic."""
    frames: int | None = None
    """Frames of the held-out clips and of the faithfulness rollouts (pose 0 included): None =
    the model's window (``max_frames``). A smaller value measures a longer-window model over the
    horizon of a shorter one, so that their figures compare."""
    choice_horizon: int | None = None
    """Frames of the plan-choice rollouts (pose 0 included): None = each set's whole recorded
    future, to the episode's end where its success is decided; past the model's window the
    prediction chains windows (dreamx_phi_ros.predictor.chain)."""

    plan_poses: Literal["action", "state"] = "state"
    """Where the held-out clips' plan poses come from (``ClipConfig.plan_poses``): the measured
    TCP poses (``state``) or the commanded ones (``action``, what the candidate sets and a
    planner give). Read them as the model was trained on them."""

    autoencoded: bool = True
    """Also rank each set's true end frames as the model's VAE draws them (:func:`autoencoded_ends`):
    the plan choice the autoencoder allows. Needs a model with a VAE (not a test double)."""

    def __post_init__(self) -> None:
        for name in ("clips", "clip_every", "teacher_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise EvalError(f"EvalConfig.{name}={value!r} is not valid; expected an int >= 1")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise EvalError(f"EvalConfig.seed={self.seed!r} is not valid; expected an int >= 0")
        if not self.camera:
            raise EvalError("EvalConfig.camera='' is not valid; expected a camera name")
        if self.frames is not None and (not isinstance(self.frames, int) or self.frames < 2):
            raise EvalError(f"EvalConfig.frames={self.frames!r} is not valid; expected None (the "
                            "model's window) or an int >= 2")
        if self.choice_horizon is not None and (not isinstance(self.choice_horizon, int)
                                                or self.choice_horizon < 2):
            raise EvalError(f"EvalConfig.choice_horizon={self.choice_horizon!r} is not valid; "
                            "expected None (the episode's end) or an int >= 2")
        if not (math.isfinite(self.min_true_diff) and self.min_true_diff >= 0):
            raise EvalError(
                f"EvalConfig.min_true_diff={self.min_true_diff!r} is not valid; expected >= 0")
        if not (math.isfinite(self.lookalike_psnr) and 0 < self.lookalike_psnr <= 100):
            raise EvalError(  # 100 dB is psnr()'s cap: the goal is always its own look-alike
                f"EvalConfig.lookalike_psnr={self.lookalike_psnr!r} is not valid; expected a "
                "PSNR in (0, 100] dB")
        if self.plan_poses not in ("action", "state"):
            raise EvalError(f"EvalConfig.plan_poses={self.plan_poses!r} is not valid; expected "
                            "'action' or 'state'")
