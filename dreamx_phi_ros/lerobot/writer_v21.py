"""LeRobot format v2.1 (lerobot 0.3.3): one parquet and one mp4 per episode.

``data/chunk-{chunk:03d}/episode_{index:06d}.parquet``,
``videos/chunk-{chunk:03d}/{video_key}/episode_{index:06d}.mp4`` with chunk = index // 1000;
``meta/info.json``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, ``meta/episodes_stats.jsonl``.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from dreamx_phi_ros.lerobot import layout, stats
from dreamx_phi_ros.lerobot.video import video_info

DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


def _place(src: Path, dst: Path) -> None:
    """Hard-link (same file system) or copy a staged file into the dataset."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8") as f:
        for row in rows:
            f.write(json.dumps(row, ensure_ascii=False) + "\n")


def write(
    root: Path,
    episodes: list[layout.Staged],
    *,
    features: dict[str, dict[str, Any]],
    fps: int,
    robot_type: str | None,
    tasks: list[str],
) -> None:
    """Write the dataset into the (new, empty) folder ``root``."""
    video_keys = [k for k, ft in features.items() if ft["dtype"] == "video"]
    task_index = {t: i for i, t in enumerate(tasks)}
    episode_rows, stats_rows = [], []
    total = 0
    for e, ep in enumerate(episodes):
        chunk = e // layout.CHUNKS_SIZE
        table, ep_stats = layout.episode_table(
            ep,
            episode_index=e,
            start_index=total,
            task_indices=[task_index[t] for t in ep.meta["tasks"]],
            features=features,
            fmt="v2.1",
        )
        path = root / DATA_PATH.format(episode_chunk=chunk, episode_index=e)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for key in video_keys:
            _place(
                ep.dir / f"{key}.mp4",
                root / VIDEO_PATH.format(episode_chunk=chunk, video_key=key, episode_index=e),
            )
        episode_rows.append({"episode_index": e, "tasks": ep.meta["tasks"], "length": ep.length})
        stats_rows.append({"episode_index": e, "stats": stats.to_json(ep_stats)})
        total += ep.length
    for key in video_keys:
        features[key]["info"] = video_info(
            root / VIDEO_PATH.format(episode_chunk=0, video_key=key, episode_index=0)
        )
    n = len(episodes)
    info = {
        "codebase_version": "v2.1",
        "robot_type": robot_type,
        "total_episodes": n,
        "total_frames": total,
        "total_tasks": len(tasks),
        "total_videos": n * len(video_keys),
        "total_chunks": (n - 1) // layout.CHUNKS_SIZE + 1 if n else 0,
        "chunks_size": layout.CHUNKS_SIZE,
        "fps": int(fps),
        "splits": {"train": f"0:{n}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video_keys else None,
        "features": features,
    }
    layout.write_json(root / layout.INFO_PATH, info)
    _jsonl(root / "meta/episodes.jsonl", episode_rows)
    _jsonl(root / "meta/tasks.jsonl", [{"task_index": i, "task": t} for i, t in enumerate(tasks)])
    _jsonl(root / "meta/episodes_stats.jsonl", stats_rows)
