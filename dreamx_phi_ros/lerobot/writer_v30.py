"""LeRobot format v3.0 (lerobot 0.4.x): episodes packed into chunked files.

``data/chunk-{c:03d}/file-{f:03d}.parquet`` (a new file once 100 MB would be passed),
``videos/{video_key}/chunk-{c:03d}/file-{f:03d}.mp4`` (episodes concatenated without re-encoding,
a new file once 200 MB would be passed; each episode's ``from_timestamp``/``to_timestamp`` locate
it), ``meta/episodes/chunk-000/file-000.parquet`` (one row per episode: indices, file locations,
flattened ``stats/<feature>/<stat>``), ``meta/tasks.parquet`` (task strings as the pandas index,
column task_index), ``meta/stats.json`` (aggregated, with quantiles), ``meta/info.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import av
import pyarrow as pa
import pyarrow.parquet as pq

from dreamx_phi_ros.lerobot import layout, stats
from dreamx_phi_ros.lerobot.errors import ConvertError
from dreamx_phi_ros.lerobot.video import duration_s, video_info

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200


def next_file(chunk: int, file: int, chunks_size: int = layout.CHUNKS_SIZE) -> tuple[int, int]:
    """lerobot's ``update_chunk_file_indices``."""
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def concatenate(inputs: list[Path], output: Path) -> None:
    """Stream-copy mp4 files one after another into ``output`` (as lerobot's
    ``concatenate_video_files``: the concat demuxer, no re-encoding)."""
    output.parent.mkdir(parents=True, exist_ok=True)
    if len(inputs) == 1:
        try:
            os.link(inputs[0], output)
        except OSError:
            shutil.copyfile(inputs[0], output)
        return
    with tempfile.NamedTemporaryFile("w", suffix=".ffconcat", delete=False) as listing:
        listing.write("ffconcat version 1.0\n")
        for path in inputs:  # quoted as FFmpeg reads it: a ' closes the quotes, \' is one, ' reopens
            quoted = str(path.resolve()).replace("'", "'\\''")
            listing.write(f"file '{quoted}'\n")
    try:
        with (
            av.open(listing.name, "r", format="concat", options={"safe": "0"}) as source,
            av.open(str(output), "w", options={"movflags": "faststart"}) as target,
        ):
            mapping = {}
            for stream in source.streams:
                if stream.type == "video":
                    mapping[stream.index] = target.add_stream_from_template(stream, opaque=True)
                    mapping[stream.index].time_base = stream.time_base
            for packet in source.demux():
                if packet.stream.index not in mapping or packet.dts is None:
                    continue
                packet.stream = mapping[packet.stream.index]
                target.mux(packet)
    except av.error.FFmpegError as error:
        raise ConvertError(
            f"{output}: the {len(inputs)} episode videos ({inputs[0]}, ...) do not concatenate: {error}"
        ) from None
    finally:
        Path(listing.name).unlink()


def _tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``."""
    table = pa.table(
        {
            "task_index": pa.array(range(len(tasks)), pa.int64()),
            "__index_level_0__": pa.array(tasks, pa.string()),
        }
    )
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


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
    rows: list[dict[str, Any]] = []
    all_stats: list[dict[str, stats.Stats]] = []

    # 1. frame tables, packed into data files
    chunk, file, file_bytes, total = 0, 0, 0, 0
    writer: pq.ParquetWriter | None = None
    try:
        for e, ep in enumerate(episodes):
            table, ep_stats = layout.episode_table(
                ep,
                episode_index=e,
                start_index=total,
                task_indices=[task_index[t] for t in ep.meta["tasks"]],
                features=features,
                fmt="v3.0",
            )
            if writer is not None and file_bytes + table.nbytes >= DATA_FILE_MB * 2**20:
                writer.close()
                writer = None
                chunk, file = next_file(chunk, file)
                file_bytes = 0
            if writer is None:
                path = root / DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(
                    path, schema=table.schema, compression="snappy", use_dictionary=True
                )
            writer.write_table(table)
            file_bytes += table.nbytes
            rows.append(
                {
                    "episode_index": e,
                    "tasks": ep.meta["tasks"],
                    "length": ep.length,
                    "data/chunk_index": chunk,
                    "data/file_index": file,
                    "dataset_from_index": total,
                    "dataset_to_index": total + ep.length,
                }
            )
            all_stats.append(ep_stats)
            total += ep.length
    finally:
        if writer is not None:
            writer.close()

    # 2. videos, concatenated per file
    for key in video_keys:
        chunk, file = 0, 0
        group: list[Path] = []
        size, offset = 0.0, 0.0
        for e, ep in enumerate(episodes):
            path = ep.dir / f"{key}.mp4"
            mb = path.stat().st_size / 2**20
            if group and size + mb >= VIDEO_FILE_MB:
                concatenate(
                    group,
                    root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file),
                )
                chunk, file = next_file(chunk, file)
                group, size, offset = [], 0.0, 0.0
            seconds = duration_s(path)
            rows[e].update(
                {
                    f"videos/{key}/chunk_index": chunk,
                    f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": offset,
                    f"videos/{key}/to_timestamp": offset + seconds,
                }
            )
            group.append(path)
            size += mb
            offset += seconds
        if group:
            concatenate(group, root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file))
        features[key]["info"] = video_info(
            root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        )

    # 3. episode metadata, tasks, statistics, info
    for row, ep_stats in zip(rows, all_stats, strict=True):
        for feature, values in ep_stats.items():
            for name, value in values.items():
                row[f"stats/{feature}/{name}"] = value.tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
    columns = {k: [row[k] for row in rows] for k in rows[0]} if rows else {}
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pydict(columns), path, compression="snappy")
    pq.write_table(_tasks_table(tasks), root / "meta/tasks.parquet")
    layout.write_json(root / "meta/stats.json", stats.to_json(stats.aggregate(all_stats)))
    n = len(episodes)
    info = {
        "codebase_version": "v3.0",
        "robot_type": robot_type,
        "total_episodes": n,
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": layout.CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": int(fps),
        "splits": {"train": f"0:{n}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video_keys else None,
        "features": features,
    }
    layout.write_json(root / layout.INFO_PATH, info)
