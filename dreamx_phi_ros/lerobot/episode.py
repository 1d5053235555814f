"""One bag -> its episodes, staged on disk (parquet of numeric columns, one mp4 per video key,
``meta.json`` with length, tasks, statistics and the synchronisation report).

Two passes over the bag, so memory stays bounded whatever its size:
1. every mapped topic; numeric messages are decoded (they are small), images contribute only
   their stamps (read from the CDR header, no deserialisation). From these the episodes, their
   fps grids, the staleness of every frame and, per video key, which message each frame uses
   are decided.
2. the image topics only; each needed message is decoded once and written to the open encoder(s),
   so at most one decoded frame per video key is held at a time.

Definitions (docs/convert.md): state per arm = [x, y, z, qx, qy, qz, qw, gripper] of the TCP in
the world frame; action at frame k = the commanded TCP pose and gripper for time t_k + 1/fps, read
from the latest plan received at or before t_k (with the default ``stamp: receive`` of the plan
streams; pose j of a plan is at header.stamp + j * period, gripper point j at header.stamp +
time_from_start, blended linearly / by slerp between them); where no plan covers that time the
action is the observed state at t_k + 1/fps (counted as ``fallback`` in the report).
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dreamx_phi_ros.lerobot import decode, stats, sync
from dreamx_phi_ros.lerobot.bag import Bag
from dreamx_phi_ros.lerobot.errors import BagError
from dreamx_phi_ros.lerobot.topics import StreamConfig, TopicMap
from dreamx_phi_ros.lerobot.video import Picture, VideoConfig, VideoEncoder

_NS = 1_000_000_000


def video_keys(topic_map: TopicMap, optional: dict[str, bool]) -> list[tuple[str, str, str]]:
    """(feature key, camera, kind) of every exported video; ``optional[key]`` enables depth/mask."""
    keys = []
    for cam, camera in topic_map.cameras.items():
        keys.append((f"observation.images.{cam}", cam, "image"))
        for kind, stream in (("depth", camera.depth), ("mask", camera.mask)):
            key = f"observation.{kind}.{cam}"
            if stream is not None and optional.get(key, stream.required):
                keys.append((key, cam, kind))
    return keys


def optional_features(topic_map: TopicMap) -> dict[str, StreamConfig]:
    """Optional features (depth, mask, extras with ``required: false``): exported only when every
    bag has them."""
    out = {}
    for cam, camera in topic_map.cameras.items():
        for kind, stream in (("depth", camera.depth), ("mask", camera.mask)):
            if stream is not None and not stream.required:
                out[f"observation.{kind}.{cam}"] = stream
    for key, extra in topic_map.extras.items():
        if not extra.stream.required:
            out[key] = extra.stream
    return out


def extra_keys(topic_map: TopicMap, optional: dict[str, bool]) -> list[str]:
    """The exported extras; ``optional[key]`` enables one with ``required: false``."""
    return [k for k, extra in topic_map.extras.items() if optional.get(k, extra.stream.required)]


@dataclass(kw_only=True, slots=True)
class _Stream:
    label: str
    kind: str
    cfg: StreamConfig
    topic: str
    required: bool
    recv: list[int] = field(default_factory=list)
    head: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    kept: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    duplicates: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Stamps of the messages left out for an equal stamp on the next one (counted per episode)."""

    def finish(self) -> None:
        raw = np.array(self.head if self.cfg.stamp == "header" else self.recv, dtype=np.int64)
        self.kept = sync.check_monotonic(raw, self.topic, self.cfg.stamp)
        self.stamps = raw[self.kept]
        left_out = np.ones(raw.size, dtype=bool)
        left_out[self.kept] = False
        self.duplicates = raw[left_out]
        if self.values:
            self.values = [self.values[i] for i in self.kept]
        if self.kind == "pose" and self.values:
            try:
                checked = decode.checked_poses(np.stack(self.values), f"{self.topic} pose")
            except BagError as error:
                raise self._bad_pose(error) from None
            self.values = list(checked)
        if self.kind == "plan" and self.values:  # one batched check for every planned pose
            sizes = [len(poses) for _, poses in self.values]
            try:
                flat = decode.checked_poses(
                    np.concatenate([poses for _, poses in self.values]), f"{self.topic} plan"
                )
            except BagError as error:
                raise self._bad_pose(error) from None
            parts = np.split(flat, np.cumsum(sizes)[:-1])
            self.values = [(start, part) for (start, _), part in zip(self.values, parts, strict=True)]

    def _bad_pose(self, error: BagError) -> BagError:
        """The batched check failed: the error of the first bad message, naming its index on the
        topic, its time and the pose in it (the batch knows only a flat index)."""
        for m, value in enumerate(self.values):
            poses = np.reshape(value, (1, 7)) if self.kind == "pose" else value[1]
            when = "stamp" if self.cfg.stamp == "header" else "received"
            what = f"{self.topic} message {int(self.kept[m])} ({when} {self.stamps[m] * 1e-9:.9f} s)"
            names = ["pose"] if self.kind == "pose" else [f"pose {j}" for j in range(len(poses))]
            try:
                decode.checked_poses(poses, what, names)
            except BagError as bad:
                return bad
        return BagError(f"{self.topic}: {error}")


@dataclass(kw_only=True, slots=True)
class _Piece:
    """A part of the bag that becomes one episode: its grid and per-stream selections."""

    grid: np.ndarray
    selections: dict[str, sync.Selection]
    reports: dict[str, sync.StreamReport]
    dropped_frames: int = 0
    stale_frames: int = 0


def _value_decoder(kind: str, topic_map: TopicMap, arms: list[str], field_path: str) -> Callable[[Any], Any]:
    if kind == "pose":
        return decode.posestamped7
    if kind == "grippers":

        def grippers(msg: Any) -> np.ndarray:
            positions = decode.jointstate_positions(msg)
            names = [topic_map.joint(a) for a in arms]
            missing = [n for n in names if n not in positions]
            if missing:
                raise BagError(f"gripper JointState has names {sorted(positions)}, missing {missing}")
            return np.array([positions[n] for n in names], dtype=np.float64)

        return grippers
    if kind == "plan":
        return lambda msg: (decode.stamp_ns(msg.header.stamp), decode.posearray7(msg))
    if kind == "plan_gripper":
        return lambda msg: (decode.stamp_ns(msg.header.stamp), decode.jointtrajectory(msg))
    if kind == "instruction":
        return decode.text
    if kind == "extra":
        return lambda msg: decode.field_vector(msg, field_path)
    return lambda msg: None


_TYPES: dict[str, tuple[str, ...]] = {
    "video": ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"),
    "pose": ("geometry_msgs/msg/PoseStamped",),
    "plan": ("geometry_msgs/msg/PoseArray",),
    "grippers": ("sensor_msgs/msg/JointState",),
    "plan_gripper": ("trajectory_msgs/msg/JointTrajectory",),
    "instruction": ("std_msgs/msg/String",),
}
"""The message types each kind of stream reads (extras and the episode marker take any)."""


def _open_streams(
    bag: Bag, topic_map: TopicMap, keys: list[tuple[str, str, str]], extras: list[str]
) -> tuple[dict[str, _Stream], dict[str, str]]:
    """Resolve every stream's topic in the bag (errors list what the bag has) and check its type."""
    streams: dict[str, _Stream] = {}
    fields: dict[str, str] = {}

    def add(label: str, kind: str, cfg: StreamConfig | None, required: bool) -> None:
        if cfg is None:
            return
        topic = bag.resolve(cfg, label, required=required)
        if topic is None:
            return
        expected = _TYPES.get(kind)
        if expected is not None and bag.topics[topic] not in expected:
            raise BagError(
                f"{bag.path}: {label} reads {topic} as {' or '.join(expected)}, but the bag "
                f"records it as {bag.topics[topic]}; map {label} to a topic of that type with "
                "--config topics.yaml"
            )
        streams[label] = _Stream(label=label, kind=kind, cfg=cfg, topic=topic, required=required)

    for key, cam, kind in keys:
        camera = topic_map.cameras[cam]
        cfg = camera.image if kind == "image" else camera.depth if kind == "depth" else camera.mask
        add(key, "video", cfg, True)
    for arm, arm_cfg in topic_map.arms.items():
        add(f"{arm}.pose", "pose", arm_cfg.pose, True)
        if topic_map.action_source == "plan":
            add(
                f"{arm}.plan",
                "plan",
                arm_cfg.plan,
                arm_cfg.plan.required if arm_cfg.plan else False,
            )
    add("grippers", "grippers", topic_map.grippers, True)
    if topic_map.action_source == "plan" and topic_map.gripper_plan is not None:
        add("gripper.plan", "plan_gripper", topic_map.gripper_plan, topic_map.gripper_plan.required)
    add("task", "instruction", topic_map.instruction, topic_map.default_task is None)
    for key in extras:  # exported: every bag has it, checked for staleness like the others
        add(key, "extra", topic_map.extras[key].stream, True)
        fields[key] = topic_map.extras[key].field
    if topic_map.episodes.split == "marker":
        marker = StreamConfig(topics=(topic_map.episodes.marker_topic,), stamp="receive")
        add("episode.marker", "marker", marker, True)
    return streams, fields


_FAST: dict[str, tuple[str, Callable[[bytes], Any]]] = {
    "pose": ("geometry_msgs/msg/PoseStamped", decode.cdr_posestamped7),
    "plan": ("geometry_msgs/msg/PoseArray", decode.cdr_posearray7),
    "plan_gripper": ("trajectory_msgs/msg/JointTrajectory", decode.cdr_jointtrajectory),
}
"""Kinds whose values are read straight from the CDR bytes (poses are checked in one batch by
``msg_adapters`` afterwards, in ``_Stream.finish``)."""


def _first_pass(bag: Bag, streams: dict[str, _Stream], topic_map: TopicMap, fields: dict[str, str]) -> None:
    arms = list(topic_map.arms)
    by_topic: dict[str, list[_Stream]] = {}
    for s in streams.values():
        by_topic.setdefault(s.topic, []).append(s)
    decoders = {
        s.label: _value_decoder(s.kind, topic_map, arms, fields.get(s.label, "")) for s in streams.values()
    }
    ordinals = dict.fromkeys(by_topic, -1)
    for topic, recv, raw in bag.messages(by_topic):
        group = by_topic[topic]
        ordinals[topic] += 1
        if all(s.kind == "video" for s in group):
            head = decode.header_stamp_ns(raw) if any(s.cfg.stamp == "header" for s in group) else 0
            for s in group:
                s.recv.append(recv)
                s.head.append(head)
            continue
        if len(group) == 1 and group[0].kind in _FAST:
            s = group[0]
            if bag.topics[topic] == _FAST[s.kind][0]:
                try:
                    value = _FAST[s.kind][1](raw)
                except BagError as error:
                    raise BagError(f"{bag.path}: {topic}: message {ordinals[topic]}: {error}") from None
                if value is not None:
                    s.recv.append(recv)
                    s.head.append(decode.header_stamp_ns(raw))
                    s.values.append(value if s.kind == "pose" else (s.head[-1], value))
                    continue
        msg = bag.deserialize(raw, topic, ordinals[topic])
        for s in group:
            s.recv.append(recv)
            if s.cfg.stamp == "header":
                if not hasattr(msg, "header"):
                    raise BagError(
                        f"{bag.path}: {topic} ({bag.topics[topic]}) has no header; set "
                        f"stamp: receive for {s.label} in the topic map"
                    )
                s.head.append(decode.stamp_ns(msg.header.stamp))
            try:
                s.values.append(decoders[s.label](msg))
            except BagError as error:
                raise BagError(f"{bag.path}: {topic}: message {ordinals[topic]}: {error}") from None
    for s in streams.values():
        s.finish()


def _windows(streams: dict[str, _Stream], topic_map: TopicMap) -> list[tuple[int, int]]:
    """Time windows [start, end) of the bag's episodes."""
    big = np.iinfo(np.int64).max
    split = topic_map.episodes
    if split.split == "marker":
        marks = sorted(int(t) for t in streams["episode.marker"].stamps)
        edges = [-big, *marks, big]
        return list(itertools.pairwise(edges))
    if split.split == "gap":
        ref = next(s for s in streams.values() if s.kind == "video").stamps
        gaps = np.flatnonzero(np.diff(ref) > split.gap_s * _NS)
        cuts = [int(ref[i] + (ref[i + 1] - ref[i]) // 2) for i in gaps]
        edges = [-big, *cuts, big]
        return list(itertools.pairwise(edges))
    return [(-big, big)]


def _restrict(s: _Stream, lo: int, hi: int) -> tuple[int, int]:
    a = int(np.searchsorted(s.stamps, lo, side="left"))
    b = int(np.searchsorted(s.stamps, hi, side="left"))
    return a, b


_CHECKED = ("video", "pose", "grippers", "extra")


def _pieces(
    streams: dict[str, _Stream], topic_map: TopicMap, bag_path: Path
) -> tuple[list[_Piece], list[str]]:
    """Cut the bag into episodes on the fps grid; returns the pieces and the skipped reasons."""
    fps = topic_map.fps
    checked = [s for s in streams.values() if s.kind in _CHECKED and s.required]
    pieces: list[_Piece] = []
    skipped: list[str] = []
    for w, (lo, hi) in enumerate(_windows(streams, topic_map)):
        spans = {s.label: _restrict(s, lo, hi) for s in checked}
        if all(a == b for a, b in spans.values()):
            continue
        where = f"{bag_path} episode window {w}"
        empty = [label for label, (a, b) in spans.items() if a == b]
        if empty:
            skipped.append(f"{where}: no messages on {', '.join(empty)} in this window")
            continue
        t0 = max(int(streams[k].stamps[a]) for k, (a, _) in spans.items())
        t1 = min(int(streams[k].stamps[b - 1]) for k, (_, b) in spans.items())
        n = int(np.floor((t1 - t0) * fps / _NS + 1e-3)) + 1 if t1 >= t0 else 0
        if n < topic_map.episodes.min_frames:
            skipped.append(
                f"{where}: only {max(n, 0)} frame(s) at {fps} fps where every required stream "
                f"has data (minimum {topic_map.episodes.min_frames})"
            )
            continue
        grid = t0 + np.round(np.arange(n) * (_NS / fps)).astype(np.int64)
        selections: dict[str, sync.Selection] = {}
        stale = np.zeros(n, dtype=bool)
        worst: dict[str, int] = {}
        for s in streams.values():
            if s.kind in ("marker",):
                continue
            a, b = _restrict(s, lo, hi) if s.kind in _CHECKED else (0, s.stamps.size)
            sel = sync.select(s.stamps[a:b], grid, s.cfg.policy)
            sel = sync.Selection(lo=sel.lo + a, hi=sel.hi + a, weight=sel.weight, age_s=sel.age_s)
            selections[s.label] = sel
            if s.kind in _CHECKED and s.required:
                bad = sel.age_s > s.cfg.max_age(fps)
                if bad.any():
                    worst[s.label] = int(bad.sum())
                stale |= bad
        reports = {
            label: sync.report(
                streams[label].topic,
                streams[label].cfg.policy,
                streams[label].stamps,
                grid,
                sel,
                streams[label].cfg.max_age(fps),
                streams[label].duplicates,
            )
            for label, sel in selections.items()
            if streams[label].kind in _CHECKED
        }
        if not stale.any() or topic_map.on_stale == "fill":
            pieces.append(
                _Piece(grid=grid, selections=selections, reports=reports, stale_frames=int(stale.sum()))
            )
            continue
        detail = ", ".join(
            f"{k} {v} frame(s) (max age {reports[k].max_age_s:.3f} s > {streams[k].cfg.max_age(fps):.3f} s)"
            for k, v in worst.items()
        )
        first = int(np.flatnonzero(stale)[0])
        if topic_map.on_stale == "skip":
            skipped.append(
                f"{where}: {int(stale.sum())} of {n} frames have a stale required stream "
                f"(first at frame {first}, t={grid[first] * 1e-9:.3f} s): {detail}; "
                "set on_stale: split or fill, or raise max_age_s"
            )
            continue
        runs = np.split(np.arange(n), np.flatnonzero(np.diff(stale.astype(np.int8)) != 0) + 1)
        first_run = True
        for run in runs:
            if stale[run[0]]:
                continue
            if run.size < topic_map.episodes.min_frames:
                skipped.append(f"{where}: a {run.size}-frame run between stale frames is too short")
                continue
            sub = {
                k: sync.Selection(lo=v.lo[run], hi=v.hi[run], weight=v.weight[run], age_s=v.age_s[run])
                for k, v in selections.items()
            }
            sub_reports = {
                k: sync.report(
                    streams[k].topic,
                    streams[k].cfg.policy,
                    streams[k].stamps,
                    grid[run],
                    sel,
                    streams[k].cfg.max_age(fps),
                    streams[k].duplicates,
                )
                for k, sel in sub.items()
                if streams[k].kind in _CHECKED
            }
            pieces.append(
                _Piece(
                    grid=grid[run],
                    selections=sub,
                    reports=sub_reports,
                    dropped_frames=int(stale.sum()) if first_run else 0,
                )
            )
            first_run = False
    return pieces, skipped


def _resample(s: _Stream, sel: sync.Selection, quats: tuple[slice, ...] = ()) -> np.ndarray:
    values = np.stack(s.values).astype(np.float64)
    return sync.apply(values, sel, quats)


def _plan_period(streams: dict[str, _Stream], topic_map: TopicMap, bag_path: Path) -> float | None:
    if topic_map.plan_period_s is not None:
        return topic_map.plan_period_s
    gp = streams.get("gripper.plan")
    if gp is not None:
        for _, (_, _, times) in gp.values:
            if times.size > 1:
                return float(np.median(np.diff(times)))
    if any(s.kind == "plan" for s in streams.values()):
        raise BagError(
            f"{bag_path}: the plan period is unknown (no gripper plan with two or more points); "
            "set plan_period_s in the topic map"
        )
    return None


def _plan_values(
    plans: list[tuple[int, np.ndarray, np.ndarray]],
    plan_stamps: np.ndarray,
    grid: np.ndarray,
    ahead_ns: int,
    quat: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Plan values at grid + ahead from the latest plan whose stream stamp (receive time by
    default) is at or before each grid time. A plan is (header.stamp ns, points (P, D), their
    times from header.stamp in s (P,), increasing); returns (values (N, D) with NaN where no plan
    covers the time, covered mask)."""
    dim = plans[0][1].shape[1] if plans else 1
    out = np.full((grid.size, dim), np.nan)
    idx = np.searchsorted(plan_stamps, grid, side="right") - 1
    for k, (t, i) in enumerate(zip(grid, idx, strict=True)):
        if i < 0:
            continue
        start, points, times = plans[i]
        at = (t + ahead_ns - start) * 1e-9
        if points.shape[0] == 0 or at < times[0] or at > times[-1]:
            continue
        j0 = min(int(np.searchsorted(times, at, side="right")) - 1, points.shape[0] - 1)
        j1 = min(j0 + 1, points.shape[0] - 1)
        w = np.array([(at - times[j0]) / (times[j1] - times[j0]) if j1 > j0 else 0.0])
        row = points[j0] * (1 - w) + points[j1] * w
        if quat:
            row[3:7] = sync.slerp(points[j0 : j0 + 1, 3:7], points[j1 : j1 + 1, 3:7], w)[0]
        out[k] = row
    return out, ~np.isnan(out).any(axis=1)


def _numeric(
    piece: _Piece, streams: dict[str, _Stream], topic_map: TopicMap, period_s: float | None
) -> tuple[dict[str, np.ndarray], dict[str, int], list[str]]:
    """observation.state, action, extras (float32) and the task of every frame."""
    arms = list(topic_map.arms)
    fps = topic_map.fps
    grid = piece.grid
    ahead = grid + _NS // fps

    def state_at(times: np.ndarray) -> np.ndarray:
        parts = []
        g = streams["grippers"]
        g_vals = _resample(g, sync.select(g.stamps, times, g.cfg.policy))
        for a, arm in enumerate(arms):
            p = streams[f"{arm}.pose"]
            parts.append(_resample(p, sync.select(p.stamps, times, p.cfg.policy), (slice(3, 7),)))
            parts.append(g_vals[:, a : a + 1])
        return np.concatenate(parts, axis=1)

    state = state_at(grid)
    nxt = state_at(np.minimum(ahead, int(grid[-1])))
    action = nxt.copy()
    fallback: dict[str, int] = {}
    if topic_map.action_source == "plan":
        gp = streams.get("gripper.plan")
        for a, arm in enumerate(arms):
            cols = slice(a * 8, a * 8 + 7)
            s = streams.get(f"{arm}.plan")
            covered = np.zeros(grid.size, dtype=bool)
            if s is not None and period_s is not None:
                poses = [(start, p, np.arange(len(p)) * period_s) for start, p in s.values]
                vals, covered = _plan_values(poses, s.stamps, grid, _NS // fps, True)
                action[covered, cols] = vals[covered]
            g_cov = np.zeros(grid.size, dtype=bool)
            if gp is not None:
                joint = topic_map.joint(arm)
                plans = []
                for start, (names, positions, times) in gp.values:
                    col = names.index(joint) if joint in names else None
                    plans.append(
                        (
                            start,
                            positions[:, col : col + 1] if col is not None else np.zeros((0, 1)),
                            times,
                        )
                    )
                g_vals, g_cov = _plan_values(plans, gp.stamps, grid, _NS // fps, False)
                action[g_cov, a * 8 + 7] = g_vals[g_cov, 0]
            fallback[f"{arm}.pose"] = int((~covered).sum())
            fallback[f"{arm}.gripper"] = int((~g_cov).sum())
    gp = streams.get("gripper.plan")
    planned = topic_map.action_source == "plan" and gp is not None
    for key, values, topic in (("observation.state", state, streams["grippers"].topic),
                               ("action", action, gp.topic if planned and gp else streams["grippers"].topic)):
        _check_openings(key, values, arms, grid, topic)
    out = {"observation.state": state.astype(np.float32), "action": action.astype(np.float32)}
    for key, extra in topic_map.extras.items():
        if key not in streams:
            continue
        s = streams[key]
        sizes = {v.size for v in s.values}
        if len(sizes) > 1:
            raise BagError(f"{key} on {s.topic}: field length changes between messages {sorted(sizes)}")
        if extra.names is not None and sizes and {len(extra.names)} != sizes:
            raise BagError(
                f"{key} on {s.topic}: {len(extra.names)} names {list(extra.names)} for "
                f"{sizes.pop()} value(s) of field {extra.field!r} per message; give one name per value"
            )
        out[key] = _resample(s, piece.selections[key]).astype(np.float32)
    tasks: list[str]
    if "task" in streams:
        s = streams["task"]
        idx = np.searchsorted(s.stamps, grid, side="right") - 1
        tasks = [str(s.values[max(int(i), 0)]) for i in idx]
    else:
        tasks = [str(topic_map.default_task)] * grid.size
    return out, fallback, tasks


OPENING_TOLERANCE = 1e-3
"""How far outside [0, 1] a gripper opening may be (rounding) before it is refused."""


def _check_openings(key: str, values: np.ndarray, arms: list[str], grid: np.ndarray, topic: str) -> None:
    """Gripper openings are exported as recorded; they must be in [0, 1] (0 closed, 1 open), the
    model's and the node's convention, not joint units (metres, radians)."""
    for a, arm in enumerate(arms):
        column = values[:, a * 8 + 7]
        bad = np.flatnonzero(~((column >= -OPENING_TOLERANCE) & (column <= 1 + OPENING_TOLERANCE)))
        if bad.size:
            k = int(bad[0])
            raise BagError(
                f"{key} {arm}_gripper from {topic}: opening {float(column[k])!r} at frame {k} "
                f"({grid[k] * 1e-9:.3f} s; {bad.size} frame(s) outside [0, 1], range "
                f"{np.nanmin(column):.4g} to {np.nanmax(column):.4g}); expected 0 (closed) to 1 "
                "(open): publish the opening normalised by the gripper's stroke, not in joint units"
            )


def _to_picture(kind: str, msg: Any, depth_max_m: float) -> Picture:
    if kind == "image":
        planes = decode.jpeg_yuv420(msg)
        if planes is not None:
            return Picture(height=planes[0], width=planes[1], yuv=planes[2])
        return Picture.from_rgb(decode.to_rgb(msg))
    if kind == "depth":
        depth = decode.to_depth_m(msg)
        gray = (np.clip(depth / depth_max_m, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    else:
        gray = decode.to_mask(msg)
    return Picture.from_gray(np.ascontiguousarray(gray))


@dataclass(kw_only=True, slots=True)
class _VideoJob:
    key: str
    kind: str
    topic: str
    need: list[tuple[int, int, int]]  # (message ordinal, episode, frame) in order
    ptr: int = 0
    encoder: VideoEncoder | None = None
    episode: int = -1
    shape: tuple[int, int] | None = None
    counts: dict[int, np.ndarray] = field(default_factory=dict)
    """Per episode: pixel-value counts (3, 256) of the frames sampled for statistics."""


def _second_pass(
    bag: Bag,
    streams: dict[str, _Stream],
    keys: list[tuple[str, str, str]],
    pieces: list[_Piece],
    dirs: list[Path],
    topic_map: TopicMap,
    video: VideoConfig,
) -> dict[int, dict[str, dict[str, Any]]]:
    """Decode and encode every video; returns per episode, per key: shape and sampled frames."""
    jobs: list[_VideoJob] = []
    for key, _, kind in keys:
        s = streams[key]
        need = [
            (int(s.kept[i]), e, f)
            for e, piece in enumerate(pieces)
            for f, i in enumerate(piece.selections[key].lo)
        ]
        jobs.append(_VideoJob(key=key, kind=kind, topic=s.topic, need=need))
    by_topic: dict[str, list[_VideoJob]] = {}
    for job in jobs:
        by_topic.setdefault(job.topic, []).append(job)
    sampled = [set(stats.sample_indices(p.grid.size)) for p in pieces]
    counters = dict.fromkeys(by_topic, 0)
    results: dict[int, dict[str, dict[str, Any]]] = {e: {} for e in range(len(pieces))}
    try:
        for topic, _, raw in bag.messages(by_topic):
            ordinal = counters[topic]
            counters[topic] += 1
            for job in by_topic[topic]:
                if job.ptr >= len(job.need) or job.need[job.ptr][0] != ordinal:
                    continue
                try:
                    msg = bag.deserialize(raw, topic, ordinal)
                    picture = _to_picture(job.kind, msg, topic_map.depth_max_m)
                except BagError as error:
                    if str(error).startswith(str(bag.path)):
                        raise
                    raise BagError(f"{bag.path}: {topic}: message {ordinal}: {error}") from None
                while job.ptr < len(job.need) and job.need[job.ptr][0] == ordinal:
                    _, e, f = job.need[job.ptr]
                    _write_frame(job, e, f, picture, dirs, pieces, sampled, video, topic_map.fps, bag.path)
                    if f == pieces[e].grid.size - 1 and job.encoder is not None:
                        job.encoder.close()
                        job.encoder = None
                        results[e][job.key] = {
                            "shape": job.shape,
                            "counts": job.counts.pop(e),
                            "sampled": len(sampled[e]),
                        }
                    job.ptr += 1
    finally:
        for job in jobs:
            if job.encoder is not None:
                job.encoder.abort()
    for job in jobs:
        if job.ptr < len(job.need):
            raise BagError(f"{bag.path}: {job.topic} ended before all frames were read (truncated bag?)")
    return results


def _write_frame(
    job: _VideoJob,
    e: int,
    f: int,
    picture: Picture,
    dirs: list[Path],
    pieces: list[_Piece],
    sampled: list[set[int]],
    video: VideoConfig,
    fps: int,
    bag_path: Path,
) -> None:
    height, width = picture.height, picture.width
    if f == 0:
        job.shape = (height, width)
        job.episode = e
        job.encoder = VideoEncoder(
            dirs[e] / f"{job.key}.mp4", fps=fps, width=width, height=height, config=video
        )
    elif job.shape != (height, width):
        raise BagError(
            f"{bag_path}: image size changes mid-episode on {job.topic}: frame {f} of episode "
            f"piece {e} is {height}x{width}, the episode started at {job.shape[0]}x{job.shape[1]}"
            if job.shape
            else f"{bag_path}: {job.topic}: no first frame"
        )
    if job.encoder is None:
        raise BagError(f"{bag_path}: {job.topic}: frame {f} before the episode's first frame")
    job.encoder.write(picture)
    if f in sampled[e]:
        chw = stats.auto_downsample(picture.as_rgb().transpose(2, 0, 1))
        counts = np.stack([np.bincount(chw[c].reshape(-1), minlength=256) for c in range(3)])
        job.counts[e] = job.counts.get(e, 0) + counts


def convert_bag(
    bag_path: Path,
    stage: Path,
    topic_map: TopicMap,
    video: VideoConfig,
    fmt: stats.Format,
    optional: dict[str, bool],
) -> dict[str, Any]:
    """Stage every episode of one bag under ``stage`` (episode-NNN/ folders); returns the bag's
    result (episodes with their metadata, skipped pieces with reasons). Raises ``BagError`` when
    the whole bag cannot be converted."""
    keys = video_keys(topic_map, optional)
    with Bag(bag_path) as bag:
        streams, fields = _open_streams(bag, topic_map, keys, extra_keys(topic_map, optional))
        _first_pass(bag, streams, topic_map, fields)
        pieces, skipped = _pieces(streams, topic_map, bag_path)
        period = _plan_period(streams, topic_map, bag_path)
        numeric = [_numeric(p, streams, topic_map, period) for p in pieces]
        dirs = [stage / f"episode-{e:03d}" for e in range(len(pieces))]
        for d in dirs:
            d.mkdir(parents=True, exist_ok=True)
        videos = _second_pass(bag, streams, keys, pieces, dirs, topic_map, video)
    episodes = []
    for e, (piece, (columns, fallback, tasks)) in enumerate(zip(pieces, numeric, strict=True)):
        n = piece.grid.size
        frame_index = np.arange(n, dtype=np.int64)
        columns = {
            **columns,
            "timestamp": (frame_index / topic_map.fps).astype(np.float32),
            "frame_index": frame_index,
        }
        _write_columns(dirs[e] / "data.parquet", columns)
        ep_stats = {k: stats.vector_stats(v, fmt) for k, v in columns.items()}
        for key, _, _ in keys:
            ep_stats[key] = stats.image_stats_from_counts(
                videos[e][key]["counts"].astype(np.float64), videos[e][key]["sampled"], fmt
            )
        unique = list(dict.fromkeys(tasks))
        report = {k: r.to_dict() for k, r in piece.reports.items()}
        for k, count in fallback.items():
            report.setdefault(f"action.{k}", {"fallback": count})["fallback"] = count
        meta = {
            "length": n,
            "tasks": unique,
            "task_of_frame": [unique.index(t) for t in tasks],
            "start_s": float(piece.grid[0] * 1e-9),
            "shapes": {k: list(videos[e][k]["shape"]) for k, _, _ in keys},
            "stats": stats.to_json(ep_stats),
            "sync": {
                "streams": report,
                "stale_frames": piece.stale_frames,
                "dropped_frames": piece.dropped_frames,
            },
        }
        (dirs[e] / "meta.json").write_text(json.dumps(meta), encoding="utf-8")
        episodes.append(
            {
                "dir": dirs[e].name,
                "length": n,
                "tasks": unique,
                "shapes": meta["shapes"],
                "sync": meta["sync"],
            }
        )
    return {"bag": str(bag_path), "episodes": episodes, "skipped": skipped}


def _write_columns(path: Path, columns: dict[str, np.ndarray]) -> None:
    """Vectors as fixed-size lists; one value per frame (shape [1]) as a plain column, as lerobot
    writes a shape (1,) feature (``datasets.Value``)."""
    arrays = {}
    for key, value in columns.items():
        if value.ndim == 1 or value.shape[1] == 1:
            arrays[key] = pa.array(value.reshape(-1))
        else:
            flat = pa.array(value.reshape(-1))
            arrays[key] = pa.FixedSizeListArray.from_arrays(flat, value.shape[1])
    pq.write_table(pa.table(arrays), path)
