"""Training clips from our LeRobot datasets (v2.1 or v3.0): T+1 consecutive frames with their
state, action, plan, colour, depth and mask, decoded with PyAV.

LeRobot's timestamp rules are kept: frame k of an episode is at ``k / fps`` in its video (plus the
episode's ``from_timestamp`` in a v3.0 file); the decoded frame used is the one closest to that
time and it must lie within ``tolerance_s`` (1e-4 s, lerobot's default), else ``DatasetError``.
A clip never crosses an episode boundary.

The plan of a clip is the trajectory the arms followed over it: for arm a and clip frame k the
4x4 world-frame TCP pose from ``observation.state`` at that frame, so plan pose 0 is the current
state and predicted frame k is the camera image at frame k (the model API's convention), and the
gripper opening commanded for that frame's time (``ClipConfig.plan_gripper``). The commanded
targets are in ``action``; ``ClipConfig.plan_poses`` takes the poses from there too.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dreamx_phi_ros.lerobot.errors import ConfigError, DatasetError
from dreamx_phi_ros.lerobot.layout import state_names
from dreamx_phi_ros.lerobot.video import decode_at
from msg_adapters.errors import PoseError
from msg_adapters.pose import quaternions_to_rotations


@dataclass(frozen=True, kw_only=True, slots=True)
class ClipConfig:
    """Which clips to cut."""

    frames: int = 16
    """T: a clip has T + 1 frames (the observation and T future frames)."""
    stride: int = 1
    """Dataset frames between clip frames."""
    video_keys: tuple[str, ...] | None = None
    """Videos to decode (None = all)."""
    tolerance_s: float = 1e-4
    plan_gripper: Literal["action", "state"] = "action"
    """Where ``plan.grippers`` comes from. ``action``: the opening commanded for the frame's time
    t_k, i.e. the ``action`` row of dataset frame k - 1 (frame 0 of an episode, which has none,
    takes its own row, the command for t_1), which is what a planner sends and what the node and
    the candidate sets give the model. ``state``: the measured finger opening, which no plan knows
    beforehand: it stops at the object's width when a grasp holds and closes fully when it
    misses, so a model trained on it is fed the grasp's outcome."""
    plan_poses: Literal["action", "state"] = "state"
    """Where ``plan.poses`` comes from. ``state`` (the default, what every shipped model was
    trained on): the measured TCP poses. They carry some of the outcome too: after a grasp that
    holds, the measured arm is up to a few centimetres from where an empty one is under the same
    commands. ``action``: the TCP poses commanded for each frame's time, read as
    ``plan_gripper = "action"`` reads the opening, which is what the node and the candidate sets
    give the model."""

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ConfigError(f"frames={self.frames!r}: expected T >= 1")
        if self.stride < 1:
            raise ConfigError(f"stride={self.stride!r}: expected a positive stride")
        if not self.tolerance_s > 0:
            raise ConfigError(f"tolerance_s={self.tolerance_s!r}: expected a positive tolerance")
        if self.plan_gripper not in ("action", "state"):
            raise ConfigError(f"plan_gripper={self.plan_gripper!r}: expected 'action' or 'state'")
        if self.plan_poses not in ("action", "state"):
            raise ConfigError(f"plan_poses={self.plan_poses!r}: expected 'action' or 'state'")


def state_to_plan(state: np.ndarray, arms: list[str], *, what: str = "observation.state",
                  frames: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8 * arms) state (or action) rows -> poses (arms, N, 4, 4) and grippers (arms, N);
    ``what`` and each row's frame index (``frames``) name the row and arm in the error of a
    quaternion that is not a unit one."""
    n = state.shape[0]
    per_arm = state.reshape(n, len(arms), 8).transpose(1, 0, 2).astype(np.float64)
    names = None if frames is None else [f"row of frame {int(f)} ({arm} arm)"
                                         for arm in arms for f in frames]
    poses = np.zeros((len(arms), n, 4, 4))
    poses[..., :3, :3] = quaternions_to_rotations(per_arm[..., 3:7], what=what, names=names)
    poses[..., :3, 3] = per_arm[..., :3]
    poses[..., 3, 3] = 1.0
    return poses, per_arm[..., 7]


class ClipReader:
    """Indexable clips of a dataset folder: ``len(reader)`` clips, ``reader[i]`` -> dict."""

    def __init__(self, root: Path, config: ClipConfig | None = None) -> None:
        self.root = Path(root)
        self.config = config or ClipConfig()
        info_path = self.root / "meta/info.json"
        if not info_path.exists():
            raise DatasetError(f"{self.root}: no meta/info.json (not a LeRobot dataset?)")
        self.info: dict[str, Any] = json.loads(info_path.read_text(encoding="utf-8"))
        absent = [k for k in ("codebase_version", "fps", "features") if k not in self.info]
        if absent:
            raise DatasetError(f"{info_path}: no {absent} (not written by a LeRobot converter?)")
        self.version = self.info["codebase_version"]
        if self.version not in ("v2.1", "v3.0"):
            raise DatasetError(f"{self.root}: codebase_version {self.version!r}, expected v2.1 or v3.0")
        self.fps = int(self.info["fps"])
        features = self.info["features"]
        videos = [k for k, f in features.items() if f["dtype"] == "video"]
        if self.config.video_keys is not None:
            unknown = sorted(set(self.config.video_keys) - set(videos))
            if unknown:
                raise ConfigError(f"video_keys {unknown} not in the dataset; it has {videos}")
            videos = list(self.config.video_keys)
        self.video_keys = videos
        state = features.get("observation.state")
        names = state.get("names") if isinstance(state, dict) else None
        if not isinstance(names, list) or not names:
            what = "no feature" if state is None else "a feature without names for"
            raise DatasetError(
                f"{info_path}: {what} 'observation.state'; the clips' plans are read from it "
                "(8 values per arm, named <arm>_<value>: convert the dataset with "
                "`dreamx-phi convert`)")
        self.arms = list(dict.fromkeys(n.rsplit("_", 1)[0] for n in names))
        expected = state_names(self.arms)
        if names != expected:
            raise DatasetError(
                f"{info_path}: 'observation.state' has the names {names}; the clips' plans read "
                f"8 values per arm, {expected} (convert the dataset with `dreamx-phi convert`)")
        action = features.get("action")
        if not isinstance(action, dict) or action.get("names") != names:
            what = "no feature" if action is None else "a feature with other names than the state for"
            raise DatasetError(
                f"{info_path}: {what} 'action'; the clips read the commanded poses and openings "
                f"from it, named as the state ({expected})")
        report = self.root / "meta/conversion.json"
        meta = json.loads(report.read_text(encoding="utf-8")) if report.exists() else {}
        self.depth_max_m = float(meta.get("depth_max_m", 2.0))
        self.episodes = self._episodes()
        self.tasks = self._tasks()
        span = self.config.frames * self.config.stride
        self._starts: list[tuple[int, int]] = [
            (e, s) for e, ep in enumerate(self.episodes) for s in range(int(ep["length"]) - span)
        ]
        self._tables: dict[Path, Any] = {}

    def _episodes(self) -> list[dict[str, Any]]:
        """Episode rows in episode_index order (as lerobot's ``load_episodes`` gives them)."""
        rows: list[dict[str, Any]] = []
        if self.version == "v2.1":
            lines = (self.root / "meta/episodes.jsonl").read_text(encoding="utf-8").splitlines()
            rows = [json.loads(line) for line in lines if line]
        else:
            for path in sorted((self.root / "meta/episodes").glob("*/*.parquet")):
                table = pq.read_table(path)
                keep = [c for c in table.column_names if not c.startswith("stats/")]
                rows += table.select(keep).to_pylist()
        return sorted(rows, key=lambda r: r["episode_index"])

    def _tasks(self) -> dict[int, str]:
        if self.version == "v2.1":
            lines = (self.root / "meta/tasks.jsonl").read_text(encoding="utf-8").splitlines()
            return {int(r["task_index"]): r["task"] for r in map(json.loads, lines) if r}
        table = pq.read_table(self.root / "meta/tasks.parquet").to_pylist()
        return {int(r["task_index"]): r["__index_level_0__"] for r in table}

    def __len__(self) -> int:
        return len(self._starts)

    def clip_starts(self) -> list[tuple[int, int]]:
        """(episode position in ``self.episodes``, start frame) of each clip, in clip order."""
        return list(self._starts)

    def clip_episodes(self) -> list[int]:
        """The episode index of each clip, in clip order (for episode-level train/eval splits)."""
        return [int(self.episodes[e]["episode_index"]) for e, _ in self._starts]

    def _rows(self, e: int, frames: np.ndarray) -> dict[str, np.ndarray]:
        ep = self.episodes[e]
        if self.version == "v2.1":
            index = int(ep["episode_index"])
            chunk = index // int(self.info["chunks_size"])
            path = self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=index)
            offset = 0
        else:
            path = self.root / self.info["data_path"].format(
                chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]
            )
            offset = -1
        if path not in self._tables:
            self._tables[path] = pq.read_table(path)
        table = self._tables[path]
        if offset == -1:
            index = table.column("index").to_numpy()
            base = int(np.searchsorted(index, int(ep["dataset_from_index"])))
        else:
            base = 0
        part = table.take(base + frames)
        out = {}
        for name in part.column_names:
            column = part.column(name).combine_chunks()
            if pa.types.is_fixed_size_list(column.type):
                out[name] = column.flatten().to_numpy().reshape(len(column), column.type.list_size)
            else:
                out[name] = column.to_numpy()
        return out

    def _video(self, e: int, key: str) -> tuple[Path, float]:
        ep = self.episodes[e]
        if self.version == "v2.1":
            index = int(ep["episode_index"])
            chunk = index // int(self.info["chunks_size"])
            return self.root / self.info["video_path"].format(
                episode_chunk=chunk, video_key=key, episode_index=index
            ), 0.0
        return self.root / self.info["video_path"].format(
            video_key=key,
            chunk_index=ep[f"videos/{key}/chunk_index"],
            file_index=ep[f"videos/{key}/file_index"],
        ), float(ep[f"videos/{key}/from_timestamp"])

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"clip {i} out of range ({len(self)} clips)")
        e, start = self._starts[i]
        frames = start + np.arange(self.config.frames + 1) * self.config.stride
        rows = self._rows(e, frames)
        episode = int(self.episodes[e]["episode_index"])
        clip: dict[str, Any] = {
            "episode_index": episode,
            "frame_index": rows["frame_index"],
            "timestamp": rows["timestamp"],
            "observation.state": rows["observation.state"].astype(np.float32),
            "action": rows["action"].astype(np.float32),
            "task": self.tasks[int(rows["task_index"][0])],
        }
        where = f"{self.root}: episode {episode}, frames {frames[0]}-{frames[-1]}:"
        try:
            clip["plan.poses"], clip["plan.grippers"] = state_to_plan(
                rows["observation.state"], self.arms, what=f"{where} observation.state",
                frames=rows["frame_index"].tolist())
            if "action" in (self.config.plan_gripper, self.config.plan_poses):
                # the command for frame k's time: the action row of frame k - 1
                command_rows = self._rows(e, np.maximum(frames - 1, 0))
                poses, grippers = state_to_plan(command_rows["action"], self.arms,
                                                what=f"{where} action",
                                                frames=command_rows["frame_index"].tolist())
                if self.config.plan_gripper == "action":
                    clip["plan.grippers"] = grippers.copy()
                if self.config.plan_poses == "action":
                    clip["plan.poses"] = poses
        except PoseError as error:
            raise DatasetError(str(error)) from None
        for key in self.video_keys:
            path, from_ts = self._video(e, key)
            times = [from_ts + float(f) / self.fps for f in frames]
            decoded = np.stack(
                [img for _, img in decode_at(path, times, tolerance_s=self.config.tolerance_s)]
            )
            if key.startswith("observation.depth."):
                clip[key] = decoded[..., 0].astype(np.float32) / 255.0 * self.depth_max_m
            elif key.startswith("observation.mask."):
                clip[key] = decoded[..., 0] >= 128
            else:
                clip[key] = decoded
        return clip
