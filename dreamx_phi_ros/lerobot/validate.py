"""`dreamx-phi validate DIR`: check a LeRobot dataset (v2.1 or v3.0) against its format.

Checked: the file set (every referenced file exists, no unreferenced parquet/mp4), totals in
info.json, the metadata fields read, per-frame columns (their arrow types as the features imply,
frame_index from 0, timestamp = frame_index / fps, episode_index, contiguous index, task_index
giving the episode's listed tasks as lerobot's loader looks them up: v2.1 by task_index in
tasks.jsonl, v3.0 by row of tasks.parquet, whose task_index must be its row; v3.0: each data file
holds its episodes' rows and no others, the index runs 0..N-1 over the files in path order),
decoded video frame counts and their times (v3.0: each episode's from/to_timestamp span is its
length, the spans in one file do not overlap), statistics keys and shapes (v3.0 quantiles
q01..q99 are optional, as for lerobot's loader, but all or none).
Every problem is printed; the exit status is 1 when there is any.
"""

from __future__ import annotations

import argparse
import json
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from dreamx_phi_ros.lerobot.errors import DatasetError

TOLERANCE_S = 1e-4
_BASIC = ("min", "max", "mean", "std", "count")
_QUANTILES = ("q01", "q10", "q50", "q90", "q99")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the ``validate`` subcommand."""
    parser.add_argument("dataset", type=Path, metavar="DIR", help="LeRobot dataset folder")
    parser.add_argument("--no-video", action="store_true", help="skip decoding the videos")


def run(args: argparse.Namespace) -> int:
    """Print the problems found (or a one-line OK); exit status 1 when there is any."""
    problems = validate(args.dataset, decode_videos=not args.no_video)
    for problem in problems:
        print(f"{args.dataset}: {problem}")
    if problems:
        print(f"{len(problems)} problem(s) in {args.dataset}")
        return 1
    info = json.loads((args.dataset / "meta/info.json").read_text(encoding="utf-8"))
    print(
        f"{args.dataset}: OK ({info['codebase_version']}, {info['total_episodes']} episodes, "
        f"{info['total_frames']} frames)"
    )
    return 0


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"missing {path.name} ({path})") from None
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path}: not valid JSON: {error}") from None


class _Fields(dict[str, Any]):
    """A metadata record (info.json, a feature, an episode row) whose missing field is reported
    with the file it belongs in, not raised as a KeyError."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, dict):
            raise DatasetError(f"{where}: expected a JSON object, got {type(data).__name__}")
        super().__init__(data)
        self.where = where

    def __missing__(self, key: str) -> Any:
        raise DatasetError(f"missing field {key!r} in {self.where}")


def _check_totals(info: dict[str, Any], expected: dict[str, Any]) -> list[str]:
    """info.json's totals and splits against the dataset's; a missing one is named as such."""
    return [f"missing field {key!r} in meta/info.json" if key not in info
            else f"meta/info.json: {key} is {info[key]!r}, expected {value!r}"
            for key, value in expected.items() if key not in info or info[key] != value]


def _jsonl(path: Path) -> list[_Fields]:
    name = path.relative_to(path.parents[1])
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise DatasetError(f"missing {name}") from None
    rows = []
    for i, line in enumerate(lines):
        if not line:
            continue
        try:
            data = json.loads(line)
        except json.JSONDecodeError as error:
            raise DatasetError(f"{name} line {i + 1}: not valid JSON: {error}") from None
        rows.append(_Fields(data, f"{name} line {i + 1}"))
    return rows


def _read_parquet(root: Path, path: Path) -> Any:
    """The table of a parquet file; a file that does not open is a DatasetError naming it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except FileNotFoundError:
        raise DatasetError(f"missing {path.relative_to(root)}") from None
    except (pa.ArrowException, OSError) as error:
        raise DatasetError(f"{path.relative_to(root)}: not a readable parquet file: {error}") from None


def _template(info: dict[str, Any], key: str, **fields: Any) -> str:
    """The path template ``info[key]``, checked to take exactly these fields."""
    template = info[key]
    wanted = ", ".join(f"{{{f}}}" for f in fields)
    if not isinstance(template, str):
        raise DatasetError(f"meta/info.json: {key} is {template!r}, expected a path template of {wanted}")
    try:
        template.format(**fields)
    except (KeyError, IndexError, ValueError) as error:
        raise DatasetError(
            f"meta/info.json: {key} {template!r} is not a path template of {wanted} "
            f"({type(error).__name__}: {error})"
        ) from None
    return template


def _positive(info: dict[str, Any], key: str, integer: bool = True) -> Any:
    """``info[key]`` when it is a positive integer (or, ``integer=False``, a positive number)."""
    value = info[key]
    kinds = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds) or not value > 0:
        kind = "integer" if integer else "number"
        raise DatasetError(f"meta/info.json: {key} is {value!r}, expected a positive {kind}")
    return value


def _fps(info: dict[str, Any]) -> tuple[Any, list[str]]:
    """The frame rate (an integer as lerobot writes it; a positive float is reported, not fatal)."""
    fps = _positive(info, "fps", integer=False)
    return fps, [] if isinstance(fps, int) else [f"meta/info.json: fps {fps!r} is not an integer"]


def validate(root: Path, *, decode_videos: bool = True) -> list[str]:
    """All problems found in the dataset at ``root`` (empty = valid)."""
    root = Path(root)
    if not root.is_dir():
        return ["no such folder" if not root.exists() else "not a folder: expected a LeRobot "
                "dataset folder (meta/info.json, data/, videos/)"]
    if not (root / "meta/info.json").exists() and (root / "metadata.yaml").is_file():
        return ["a rosbag2 bag, not a LeRobot dataset: convert it first (dreamx-phi convert "
                "BAG --out DATASET)"]
    try:
        info = _Fields(_load_json(root / "meta/info.json"), "meta/info.json")
        version = info.get("codebase_version")
        if version not in ("v2.1", "v3.0"):
            return [f"meta/info.json: codebase_version {version!r}, expected 'v2.1' or 'v3.0'"]
        features = _Fields(info["features"], "meta/info.json features")
        info["features"] = {k: _Fields(ft, f"meta/info.json feature {k!r}") for k, ft in features.items()}
        if version == "v2.1":
            return _validate_v21(root, info, decode_videos)
        return _validate_v30(root, info, decode_videos)
    except DatasetError as error:
        return [str(error)]


def _feature_lists(info: dict[str, Any]) -> tuple[list[str], list[str]]:
    features = info["features"]
    videos = [k for k, f in features.items() if f["dtype"] == "video"]
    columns = [k for k, f in features.items() if f["dtype"] not in ("video", "image")]
    return videos, columns


def _check_stats(where: str, st: Any, info: dict[str, Any], quantiles: bool) -> list[str]:
    if not isinstance(st, dict):
        return [f"{where}: statistics are {type(st).__name__} {st!r:.40}, expected an object of features"]
    problems = []
    for key, ft in info["features"].items():
        if ft["dtype"] == "string":
            continue
        if key not in st:
            problems.append(f"{where}: statistics lack feature {key!r}")
            continue
        if not isinstance(st[key], dict):
            kind = type(st[key]).__name__
            problems.append(f"{where}: statistics of {key!r} are {kind}, expected an object of min, max, ...")
            continue
        # quantiles: written by lerobot 0.4's recorder and by this converter, but not by lerobot's
        # own v2.1 -> v3.0 converter, and optional for its loader: all five or none
        present = [q for q in _QUANTILES if q in st[key]]
        wanted = (*_BASIC, *(_QUANTILES if quantiles and present else ()))
        missing = [k for k in wanted if k not in st[key]]
        if missing:
            problems.append(f"{where}: statistics of {key!r} lack {missing}")
        shape = (3, 1, 1) if ft["dtype"] in ("video", "image") else tuple(ft["shape"])
        for name, value in st[key].items():
            got = np.asarray(value).shape
            expected = (1,) if name == "count" else shape
            if got != expected:
                problems.append(f"{where}: {key}/{name} has shape {got}, expected {expected}")
    return problems


def _check_types(where: str, schema: Any, features: dict[str, Any]) -> list[str]:
    """Each column's arrow type against its feature's: shape [1] a plain value, shape [n] a
    fixed-size list of n (lerobot's loader casts the table to these and fails on a mismatch)."""
    import pyarrow as pa

    problems = []
    for column in schema:
        ft = features.get(column.name)
        if ft is None or ft["dtype"] in ("video", "image") or len(ft["shape"]) != 1:
            continue
        try:
            value = pa.type_for_alias(str(ft["dtype"]))
        except ValueError:
            continue  # not a type this check knows
        n = int(ft["shape"][0])
        if n == 1:
            expected, same = value, column.type == value
        else:
            expected = pa.list_(value, n)
            same = (
                pa.types.is_fixed_size_list(column.type)
                and column.type.list_size == n
                and column.type.value_type == value
            )
        if not same:
            problems.append(
                f"{where}: column {column.name!r} is {column.type}, expected {expected} (feature "
                f"dtype {ft['dtype']}, shape {list(ft['shape'])} in meta/info.json)"
            )
    return problems


def _check_frames(
    where: str,
    table: Any,
    ep: int,
    start: int,
    length: int,
    fps: int,
    tasks: tuple[str, dict[int, str], list[str]],
    columns: list[str],
) -> list[str]:
    """The frames of an episode; ``tasks``: the tasks file, the task of each task_index as lerobot's
    loader reads it, and the tasks the episode's metadata lists (lerobot writes its frames' set)."""
    problems = []
    names = list(table.column_names)
    if names != columns:
        problems.append(f"{where}: columns {names}, expected {columns}")
        return problems
    if table.num_rows != length:
        return [f"{where}: {table.num_rows} rows, episode length is {length}"]
    frame_index = table.column("frame_index").to_numpy()
    if not np.array_equal(frame_index, np.arange(length)):
        problems.append(f"{where}: frame_index is not 0..{length - 1}")
    ts = table.column("timestamp").to_numpy().astype(np.float64)
    err = np.abs(ts - np.arange(length) / fps)
    if err.size and err.max() > TOLERANCE_S:
        k = int(err.argmax())
        problems.append(
            f"{where}: timestamp of frame {k} is {ts[k]:.6f}, expected {k / fps:.6f} (frame_index / fps)"
        )
    if not np.all(table.column("episode_index").to_numpy() == ep):
        problems.append(f"{where}: episode_index is not {ep} on every row")
    if not np.array_equal(table.column("index").to_numpy(), np.arange(start, start + length)):
        problems.append(f"{where}: index is not {start}..{start + length - 1}")
    tasks_file, task_of, listed = tasks
    used = [int(i) for i in np.unique(table.column("task_index").to_numpy())]
    unknown = [i for i in used if i not in task_of]
    if unknown:
        problems.append(f"{where}: task_index {unknown} not in {tasks_file}")
    elif sorted({task_of[i] for i in used}) != sorted(set(listed)):
        problems.append(
            f"{where}: its frames' tasks (task_index) are {sorted({task_of[i] for i in used})}, "
            f"the episode's metadata lists {sorted(set(listed))}"
        )
    return problems


def _check_video(
    where: str,
    path: Path,
    start_s: float,
    length: int,
    fps: int,
    times: list[float] | None = None,
    whole: bool = False,
) -> list[str]:
    from dreamx_phi_ros.lerobot.video import frame_times

    if not path.exists():
        return [f"{where}: missing video {path}"]
    try:
        all_times = frame_times(path) if times is None else times
    except DatasetError as error:
        return [f"{where}: {error}"]
    if whole and len(all_times) != length:
        return [f"{where}: {path.name} decodes to {len(all_times)} frame(s), episode length is {length}"]
    inside = [t for t in all_times if start_s - TOLERANCE_S <= t < start_s + length / fps - TOLERANCE_S]
    if len(inside) != length:
        return [
            f"{where}: {path.name} decodes to {len(inside)} frame(s) in "
            f"[{start_s:.4f}, {start_s + length / fps:.4f}) s, episode length is {length}"
        ]
    err = np.abs(np.asarray(inside) - (start_s + np.arange(length) / fps))
    if err.max() > TOLERANCE_S:
        k = int(err.argmax())
        return [f"{where}: {path.name} frame {k} is at {inside[k]:.6f} s, expected {start_s + k / fps:.6f} s"]
    return []


def _validate_v21(root: Path, info: dict[str, Any], decode_videos: bool) -> list[str]:
    fps, problems = _fps(info)
    chunks_size = _positive(info, "chunks_size")
    data_path = _template(info, "data_path", episode_chunk=0, episode_index=0)
    episodes = _jsonl(root / "meta/episodes.jsonl")
    tasks = _jsonl(root / "meta/tasks.jsonl")
    ep_stats = {row["episode_index"]: row["stats"] for row in _jsonl(root / "meta/episodes_stats.jsonl")}
    videos, columns = _feature_lists(info)
    video_path = ""
    if videos:
        video_path = _template(info, "video_path", episode_chunk=0, video_key="x", episode_index=0)
    n, total = len(episodes), sum(int(e["length"]) for e in episodes)
    expected = {
        "total_episodes": n,
        "total_frames": total,
        "total_tasks": len(tasks),
        "total_videos": n * len(videos),
        "total_chunks": (n - 1) // chunks_size + 1,
        "splits": {"train": f"0:{n}"},
    }
    problems += _check_totals(info, expected)
    task_of = {t["task_index"]: t["task"] for t in tasks}  # lerobot 0.3 looks a task up by its index
    if sorted(t["task_index"] for t in tasks) != list(range(len(tasks))):
        problems.append(
            f"meta/tasks.jsonl: task_index {[t['task_index'] for t in tasks]}, expected 0..{len(tasks) - 1}, "
            "each once"
        )
    task_names = set(task_of.values())
    referenced: set[Path] = set()
    start = 0
    for e, episode in enumerate(episodes):
        if episode["episode_index"] != e:
            problems.append(f"meta/episodes.jsonl: line {e + 1} has episode_index {episode['episode_index']}")
        unknown = set(episode["tasks"]) - task_names
        if unknown:
            problems.append(f"meta/episodes.jsonl: episode {e} tasks {sorted(unknown)} not in tasks.jsonl")
        chunk = e // chunks_size
        length = int(episode["length"])
        path = root / data_path.format(episode_chunk=chunk, episode_index=e)
        referenced.add(path)
        try:
            table = _read_parquet(root, path)
        except DatasetError as error:
            problems.append(f"episode {e}: {error}")
        else:
            where = f"episode {e} ({path.relative_to(root)})"
            types = _check_types(where, table.schema, info["features"])
            problems += types or _check_frames(
                where, table, e, start, length, fps, ("meta/tasks.jsonl", task_of, episode["tasks"]), columns
            )
        for key in videos:
            vpath = root / video_path.format(episode_chunk=chunk, video_key=key, episode_index=e)
            referenced.add(vpath)
            if decode_videos:
                problems += _check_video(f"episode {e} {key}", vpath, 0.0, length, fps, whole=True)
            elif not vpath.exists():
                problems.append(f"episode {e} {key}: missing video {vpath.relative_to(root)}")
        if e not in ep_stats:
            problems.append(f"meta/episodes_stats.jsonl: no statistics for episode {e}")
        else:
            problems += _check_stats(f"meta/episodes_stats.jsonl episode {e}", ep_stats[e], info, False)
        start += length
    problems += _unreferenced(root, referenced)
    return problems


def _unreferenced(root: Path, referenced: set[Path]) -> list[str]:
    found = {p for p in root.glob("data/**/*.parquet")} | {p for p in root.glob("videos/**/*.mp4")}
    return [f"unreferenced file {p.relative_to(root)}" for p in sorted(found - referenced)]


def _validate_v30(root: Path, info: dict[str, Any], decode_videos: bool) -> list[str]:
    fps, problems = _fps(info)
    # not read by lerobot's loader, but by its recorder and aggregate_datasets to add episodes
    _positive(info, "chunks_size")
    _positive(info, "data_files_size_in_mb", integer=False)
    _positive(info, "video_files_size_in_mb", integer=False)
    data_path = _template(info, "data_path", chunk_index=0, file_index=0)
    ep_files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    if not ep_files:
        return [*problems, "missing meta/episodes/chunk-*/file-*.parquet"]
    rows: list[_Fields] = []
    for path in ep_files:
        rel = path.relative_to(root)
        rows += [_Fields(r, f"{rel} row {i}") for i, r in enumerate(_read_parquet(root, path).to_pylist())]
    if not (root / "meta/tasks.parquet").exists():
        return [*problems, "missing meta/tasks.parquet"]
    tasks = _read_parquet(root, root / "meta/tasks.parquet")
    if "task_index" not in tasks.column_names:
        problems.append("meta/tasks.parquet: no task_index column")
    elif (order := tasks.column("task_index").to_pylist()) != list(range(tasks.num_rows)):
        problems.append(
            f"meta/tasks.parquet: task_index {order}, expected 0..{tasks.num_rows - 1} in row order "
            "(lerobot 0.4 reads the task of task_index i from row i)"
        )
    names = tasks.column("__index_level_0__").to_pylist() if "__index_level_0__" in tasks.column_names else []
    task_of = dict(enumerate(names))  # by row, as lerobot 0.4 (tasks.iloc[task_index])
    task_names = set(names)
    stats = _load_json(root / "meta/stats.json")
    problems += _check_stats("meta/stats.json", stats, info, True)
    videos, columns = _feature_lists(info)
    video_path = ""
    if videos:
        video_path = _template(info, "video_path", video_key="x", chunk_index=0, file_index=0)
    n, total = len(rows), sum(int(r["length"]) for r in rows)
    expected = {
        "total_episodes": n,
        "total_frames": total,
        "total_tasks": tasks.num_rows,
        "splits": {"train": f"0:{n}"},
    }
    problems += _check_totals(info, expected)
    referenced: set[Path] = set()
    tables: dict[Path, Any] = {}
    mistyped: set[Path] = set()  # their frames are not checked further
    times: dict[Path, list[float]] = {}
    file_frames: dict[Path, int] = {}
    file_rows: dict[Path, int] = {}  # rows each data file should have: its episodes' lengths
    windows: dict[Path, list[tuple[float, float, int]]] = {}  # per video: its episodes' spans
    start = 0
    for e, row in enumerate(rows):
        where = f"episode {e}"
        if row["episode_index"] != e:
            problems.append(f"meta/episodes: row {e} has episode_index {row['episode_index']}")
        length = int(row["length"])
        if (row["dataset_from_index"], row["dataset_to_index"]) != (start, start + length):
            problems.append(
                f"{where}: dataset_from/to_index {row['dataset_from_index']}.."
                f"{row['dataset_to_index']}, expected {start}..{start + length}"
            )
        unknown = set(row["tasks"]) - task_names
        if unknown:
            problems.append(f"{where}: tasks {sorted(unknown)} not in meta/tasks.parquet")
        path = root / data_path.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        referenced.add(path)
        file_rows[path] = file_rows.get(path, 0) + length
        if path not in tables:
            try:
                tables[path] = _read_parquet(root, path)
            except DatasetError as error:
                problems.append(f"{where}: {error}")
                tables[path] = None  # reported once, for its first episode
            else:
                types = _check_types(str(path.relative_to(root)), tables[path].schema, info["features"])
                problems += types
                if types:
                    mistyped.add(path)
        table = tables[path]
        if table is not None:
            index = table.column("index").to_numpy() if "index" in table.column_names else None
            if index is None:
                problems.append(f"{path.relative_to(root)}: no index column")
            elif path not in mistyped:
                sel = np.flatnonzero((index >= start) & (index < start + length))
                part = table.take(sel) if sel.size else table.slice(0, 0)
                problems += _check_frames(
                    f"{where} ({path.relative_to(root)})",
                    part,
                    e,
                    start,
                    length,
                    fps,
                    ("meta/tasks.parquet", task_of, row["tasks"]),
                    columns,
                )
        for key in videos:
            vpath = root / video_path.format(
                video_key=key,
                chunk_index=row[f"videos/{key}/chunk_index"],
                file_index=row[f"videos/{key}/file_index"],
            )
            referenced.add(vpath)
            from_ts = float(row[f"videos/{key}/from_timestamp"])
            to_ts = float(row[f"videos/{key}/to_timestamp"])
            if abs(to_ts - from_ts - length / fps) > TOLERANCE_S:
                problems.append(
                    f"{where} {key}: from/to_timestamp span {to_ts - from_ts:.6f} s, "
                    f"expected {length / fps:.6f} s"
                )
            windows.setdefault(vpath, []).append((from_ts, to_ts, e))
            if decode_videos and vpath.exists():
                if vpath not in times:
                    from dreamx_phi_ros.lerobot.video import frame_times

                    try:
                        times[vpath] = frame_times(vpath)
                    except DatasetError as error:
                        problems.append(f"{where} {key}: {error}")
                        times[vpath] = []
                file_frames[vpath] = file_frames.get(vpath, 0) + length
                if times[vpath]:
                    problems += _check_video(f"{where} {key}", vpath, from_ts, length, fps, times[vpath])
            elif not vpath.exists():
                problems.append(f"{where} {key}: missing video {vpath.relative_to(root)}")
        ep_stats: dict[str, dict[str, Any]] = {}
        for name, value in row.items():
            if name.startswith("stats/"):
                feature, stat = name[len("stats/") :].rsplit("/", 1)
                ep_stats.setdefault(feature, {})[stat] = value
        problems += _check_stats(f"meta/episodes episode {e}", ep_stats, info, True)
        start += length
    for path, expected_rows in file_rows.items():
        if tables.get(path) is not None and tables[path].num_rows != expected_rows:
            problems.append(
                f"{path.relative_to(root)}: {tables[path].num_rows} rows, its episodes have {expected_rows}"
            )
    # lerobot's loader concatenates the data files sorted by path and takes frame i from row i
    # (delta_timestamps queries too): the index must run 0..N-1 in that order
    read = [tables[path] for path in sorted(tables)]
    if all(t is not None and "index" in t.column_names for t in read):
        index = np.concatenate([t.column("index").to_numpy() for t in read]) if read else np.arange(0)
        wrong = np.flatnonzero(index != np.arange(index.size))
        if wrong.size:
            k = int(wrong[0])
            problems.append(
                f"data/: row {k} of the data files in path order has index {index[k]}, expected {k} "
                "(lerobot's loader reads frame i from row i)"
            )
    for vpath, spans in windows.items():  # each frame of a file belongs to one episode
        spans.sort()
        for (_, end, a), (begin, _, b) in pairwise(spans):
            if begin < end - TOLERANCE_S:
                problems.append(
                    f"{vpath.relative_to(root)}: episode {b} starts at {begin:.6f} s (from_timestamp), "
                    f"before episode {a} ends at {end:.6f} s (to_timestamp): their frames overlap"
                )
    for vpath, expected_frames in file_frames.items():
        if times.get(vpath) and len(times[vpath]) != expected_frames:
            problems.append(
                f"{vpath.relative_to(root)}: decodes to {len(times[vpath])} frame(s), "
                f"its episodes have {expected_frames}"
            )
    problems += _unreferenced(root, referenced)
    return problems
