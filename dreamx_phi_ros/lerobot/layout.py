"""What both formats share: the features dictionary, info.json, the frame table of an episode.

Feature names: ``observation.images.<camera>`` (RGB video), ``observation.depth.<camera>`` and
``observation.mask.<camera>`` (videos), ``observation.state`` and ``action`` (float32, names
``<arm>_<x|y|z|qx|qy|qz|qw|gripper>``), extras under their own key, then lerobot's default
columns ``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dreamx_phi_ros.lerobot import stats
from dreamx_phi_ros.lerobot.errors import ConvertError

DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
CHUNKS_SIZE = 1000
STATE_PARTS = ("x", "y", "z", "qx", "qy", "qz", "qw", "gripper")
"""The values of one arm in ``observation.state`` and ``action``, in order (docs/convert.md)."""


def state_names(arms: list[str]) -> list[str]:
    """Names of the observation.state / action entries, in order."""
    return [f"{arm}_{part}" for arm in arms for part in STATE_PARTS]
INFO_PATH = "meta/info.json"
REPORT_PATH = "meta/conversion.json"


@dataclass(frozen=True, kw_only=True, slots=True)
class Staged:
    """One staged episode on its way into the dataset."""

    dir: Path
    meta: dict[str, Any]
    bag: str

    @property
    def length(self) -> int:
        """Frames in the episode."""
        return int(self.meta["length"])


def load_staged(directory: Path, bag: str) -> Staged:
    """Read a staged episode's meta.json."""
    meta = json.loads((directory / "meta.json").read_text(encoding="utf-8"))
    return Staged(dir=directory, meta=meta, bag=bag)


def build_features(
    video_keys: list[str],
    shapes: dict[str, list[int]],
    state_names: list[str],
    extras: dict[str, list[str] | None],
    extra_dims: dict[str, int],
) -> dict[str, dict[str, Any]]:
    """The ``features`` block of info.json (video info is added from the written files)."""
    features: dict[str, dict[str, Any]] = {}
    for key in video_keys:
        h, w = shapes[key]
        features[key] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
        }
    features["observation.state"] = {
        "dtype": "float32",
        "shape": [len(state_names)],
        "names": list(state_names),
    }
    features["action"] = {
        "dtype": "float32",
        "shape": [len(state_names)],
        "names": list(state_names),
    }
    for key, names in extras.items():
        dim = extra_dims[key]
        if names and len(names) != dim:
            raise ConvertError(
                f"extras {key!r}: {len(names)} names {list(names)} for {dim} value(s) per frame; "
                "give one name per value in the topic map"
            )
        features[key] = {
            "dtype": "float32",
            "shape": [dim],
            "names": list(names) if names else [f"{key}_{i}" for i in range(dim)],
        }
    features.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})
    return features


def hf_features(features: dict[str, dict[str, Any]], fmt: stats.Format) -> dict[str, Any]:
    """The ``datasets`` Features JSON that lerobot's writer stores in the parquet schema
    (``Sequence`` in datasets 3.x for v2.1, ``List`` in datasets 4.x for v3.0)."""
    out: dict[str, Any] = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        value = {"dtype": ft["dtype"], "_type": "Value"}
        if list(ft["shape"]) == [1]:
            out[key] = value
        else:
            out[key] = {
                "feature": value,
                "length": ft["shape"][0],
                "_type": "Sequence" if fmt == "v2.1" else "List",
            }
    return out


def episode_table(
    ep: Staged,
    *,
    episode_index: int,
    start_index: int,
    task_indices: list[int],
    features: dict[str, dict[str, Any]],
    fmt: stats.Format,
) -> tuple[pa.Table, dict[str, stats.Stats]]:
    """The episode's frame table with the dataset-wide columns, and its statistics in feature
    order (the index columns' statistics depend on where the episode lands)."""
    staged = pq.read_table(ep.dir / "data.parquet")
    n = ep.length
    frame_task = np.asarray(ep.meta["task_of_frame"], dtype=np.int64)
    extra = {
        "episode_index": np.full(n, episode_index, dtype=np.int64),
        "index": np.arange(start_index, start_index + n, dtype=np.int64),
        "task_index": np.asarray(task_indices, dtype=np.int64)[frame_task],
    }
    columns: dict[str, pa.Array | pa.ChunkedArray] = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if key in extra:
            columns[key] = pa.array(extra[key])
        elif key in staged.column_names:
            columns[key] = staged.column(key)
        else:
            raise ConvertError(
                f"{ep.dir}: staged episode lacks column {key!r} (stale parts? "
                "delete the .parts folder and convert again)"
            )
    table = pa.table(columns)
    meta = {"huggingface": json.dumps({"info": {"features": hf_features(features, fmt)}})}
    table = table.replace_schema_metadata(meta)
    staged_stats = stats.from_json(ep.meta["stats"])
    ep_stats: dict[str, stats.Stats] = {}
    for key, ft in features.items():
        if key in extra:
            ep_stats[key] = stats.vector_stats(extra[key], fmt)
        elif key in staged_stats:
            ep_stats[key] = staged_stats[key]
        elif ft["dtype"] != "string":
            raise ConvertError(f"{ep.dir}: staged statistics lack {key!r}")
    return table, ep_stats


def write_json(path: Path, data: Any) -> None:
    """JSON as lerobot writes it (indent 4, UTF-8 kept)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False), encoding="utf-8")
