"""The trainer's view of a dataset: clips of T + 1 frames with actions, mask, depth and instruction.

A clip source is anything indexable that returns :class:`Clip` (:class:`ClipSource`); the
application wraps our LeRobot reader into one, and :class:`SyntheticClips` generates clips in
memory for tests and benchmarks. Pools (seed, section 2): a clip without a plan is
action-agnostic (the action branch then sees identity poses and g = 0); synchronised cameras can
be concatenated side by side into one multi-view video (:func:`concat_views`); stationary clips
can be dropped by a motion threshold (:func:`moving_clips`). Held-out episodes for evaluation are
split off by episode, never by clip (:func:`split_by_episode`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from model.train_errors import DatasetError

__all__ = [
    "Clip",
    "ClipSource",
    "SyntheticClips",
    "concat_views",
    "moving_clips",
    "split_by_episode",
]


@dataclass(frozen=True, kw_only=True, slots=True)
class Clip:
    """One training clip; frame 0 is the observation, frames 1..T the future."""

    frames: NDArray[np.uint8]
    """(T + 1, H, W, 3) RGB."""
    instruction: str
    """The language instruction c."""
    episode: int
    """Episode the clip was cut from (held-out splits are by episode)."""
    poses: NDArray[np.float64] | None = None
    """(arms, T + 1, 4, 4) world-frame TCP poses; None for an action-agnostic clip."""
    grippers: NDArray[np.float64] | None = None
    """(arms, T + 1) openings in [0, 1]; None for an action-agnostic clip."""
    mask: NDArray[np.bool_] | None = None
    """(T + 1, H, W) manipulated-object mask, or None."""
    depth: NDArray[np.float32] | None = None
    """(T + 1, H, W) metric depth in metres, or None."""

    def __post_init__(self) -> None:
        f = self.frames
        if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8:
            raise DatasetError(
                f"Clip.frames has shape {f.shape} dtype {f.dtype}; expected (T + 1, H, W, 3) uint8"
            )
        n, h, w = f.shape[:3]
        if (self.poses is None) != (self.grippers is None):
            raise DatasetError("Clip.poses and Clip.grippers must both be given or both be None")
        if self.poses is not None and self.grippers is not None:
            if self.poses.ndim != 4 or self.poses.shape[1:] != (n, 4, 4):
                raise DatasetError(
                    f"Clip.poses has shape {self.poses.shape}; expected (arms, {n}, 4, 4)"
                )
            if self.grippers.shape != self.poses.shape[:2]:
                raise DatasetError(
                    f"Clip.grippers has shape {self.grippers.shape}; expected "
                    f"{self.poses.shape[:2]} (arms, T + 1)"
                )
        for name in ("mask", "depth"):
            value = getattr(self, name)
            if value is not None and value.shape != (n, h, w):
                raise DatasetError(
                    f"Clip.{name} has shape {value.shape}; expected ({n}, {h}, {w}) like the frames"
                )

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])


class ClipSource(Protocol):
    """What the trainer reads: ``len(source)`` clips, ``source[i] -> Clip``.

    A source may also have a ``cache_key`` string naming what else decides its clips' content
    (the dataset, cameras, frame size, where the plans come from); it enters the latent cache's
    fingerprint and the checkpoints' record of the data, which a resumed run must match.
    And a ``trained_on`` (`model.config.TrainedOnConfig`), which the trained model's config
    records so that tools read their inputs as the clips were read.
    """

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Clip: ...


class SyntheticClips:
    """Procedural clips: a coloured box pushed across a textured table by a moving 'gripper'.

    The box is the masked object, depth is a plane with the box raised, the plan moves the right
    arm along the box's path (the left arm rests). Deterministic in ``seed``; episode i is clip i.
    """

    def __init__(self, count: int, *, frames: int = 9, height: int = 32, width: int = 32,
                 seed: int = 0, arms: int = 2, with_mask: bool = True, with_depth: bool = True,
                 with_actions: bool = True) -> None:
        if count < 1 or frames < 2 or height < 8 or width < 8:
            raise DatasetError(
                f"SyntheticClips(count={count}, frames={frames}, height={height}, width={width}):"
                " expected count >= 1, frames >= 2, height and width >= 8"
            )
        self.count, self.frames, self.height, self.width = count, frames, height, width
        self.seed, self.arms = seed, arms
        self.with_mask, self.with_depth, self.with_actions = with_mask, with_depth, with_actions
        self.cache_key = json.dumps({"synthetic": [frames, height, width, seed, arms, with_mask,
                                                   with_depth, with_actions]})
        """What besides the count decides the clips (the latent cache and a resume check it)."""

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> Clip:
        if not 0 <= index < self.count:
            raise IndexError(f"clip {index} out of range ({self.count} clips)")
        rng = np.random.default_rng([self.seed, index])
        t, h, w = self.frames, self.height, self.width
        yy, xx = np.mgrid[0:h, 0:w]
        table = (np.stack([np.sin(xx / 3.0 + rng.uniform(0, 6)), np.cos(yy / 4.0),
                           np.sin((xx + yy) / 5.0)], -1) * 30 + 100)
        colour = rng.uniform(120, 255, size=3)
        size = max(2, h // 6)
        start = rng.uniform([size, size], [h - 2 * size, w / 2 - size])
        velocity = rng.uniform([-0.5, 0.8], [0.5, 1.6]) * (w / 32.0)
        frames = np.empty((t, h, w, 3), np.uint8)
        mask = np.zeros((t, h, w), bool)
        depth = np.empty((t, h, w), np.float32)
        positions = np.zeros((t, 2))
        for k in range(t):
            y0, x0 = np.clip(start + k * velocity, 0, [h - size, w - size]).astype(int)
            positions[k] = (y0, x0)
            img = table.copy()
            img[y0:y0 + size, x0:x0 + size] = colour
            # the pushing 'gripper', a dark bar left of the box
            img[y0:y0 + size, max(0, x0 - 2):x0] = 20
            frames[k] = np.clip(img, 0, 255).astype(np.uint8)
            mask[k, y0:y0 + size, x0:x0 + size] = True
            depth[k] = 1.0
            depth[k, y0:y0 + size, x0:x0 + size] = 0.9
        poses = grippers = None
        if self.with_actions:
            poses = np.tile(np.eye(4), (self.arms, t, 1, 1))
            poses[0, :, :3, 3] = [0.3, -0.2, 0.2]
            arm = self.arms - 1
            poses[arm, :, 0, 3] = positions[:, 1] / w * 0.4
            poses[arm, :, 1, 3] = positions[:, 0] / h * 0.3
            poses[arm, :, 2, 3] = 0.1
            grippers = np.zeros((self.arms, t))
            grippers[arm] = np.linspace(1.0, 0.2, t)
        return Clip(frames=frames, instruction="push the box to the right", episode=index,
                    poses=poses, grippers=grippers, mask=mask if self.with_mask else None,
                    depth=depth if self.with_depth else None)


def split_by_episode(source: ClipSource, episodes: Sequence[int], held_out: int
                     ) -> tuple[list[int], list[int]]:
    """Clip indices for training and for evaluation: the last ``held_out`` episodes are held out.

    ``episodes[i]`` is clip i's episode. With ``held_out = 0``, or no more episodes than that,
    every clip is used for both (the trainer then says so and marks its eval records
    ``on_training_clips``).
    """
    if len(episodes) != len(source):
        raise DatasetError(f"{len(episodes)} episode ids for {len(source)} clips")
    distinct = sorted(set(episodes))
    if held_out <= 0 or len(distinct) <= held_out:
        # Nothing to hold out (or too few episodes): evaluate on the training clips themselves.
        every = list(range(len(source)))
        return every, every
    evaluation = set(distinct[-held_out:])
    train = [i for i, e in enumerate(episodes) if e not in evaluation]
    held = [i for i, e in enumerate(episodes) if e in evaluation]
    return train, held


def motion_energy(frames: NDArray[np.uint8]) -> float:
    """Mean absolute frame-to-frame change, in [0, 255]."""
    f = frames.astype(np.float32)
    return float(np.abs(np.diff(f, axis=0)).mean()) if len(f) > 1 else 0.0


def moving_clips(source: ClipSource, threshold: float) -> list[int]:
    """Indices of clips whose motion energy exceeds ``threshold`` (stationary segments dropped)."""
    return [i for i in range(len(source)) if motion_energy(source[i].frames) > threshold]


def concat_views(views: Sequence[NDArray[np.uint8]]) -> NDArray[np.uint8]:
    """Synchronised camera clips ``(T + 1, H, W_k, 3)`` side by side -> one multi-view video."""
    shapes = {v.shape[:2] for v in views}
    if len(shapes) != 1:
        raise DatasetError(
            f"views have (frames, height) {sorted(shapes)}; expected the same for every camera"
        )
    return np.concatenate(list(views), axis=2)
