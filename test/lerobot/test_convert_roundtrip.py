"""Bag -> LeRobot -> validate -> read back, against the functions the synthetic bag was made of."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from convert_helpers import ONE_CAMERA, convert

from dreamx_phi_ros.lerobot.reader import ClipConfig, ClipReader
from dreamx_phi_ros.lerobot.synthetic import PLAN_LIFT, frame_value, gripper_at, pose_at
from dreamx_phi_ros.lerobot.validate import validate
from msg_adapters.pose import quaternions_to_rotations as quat_to_matrix


def _expected_state(t: np.ndarray) -> np.ndarray:
    rows = []
    for tk in t:
        row = []
        for a in range(2):
            row += [*pose_at(float(tk), a), gripper_at(float(tk), a)]
        rows.append(row)
    return np.array(rows)


def _expected_action(t: np.ndarray, fps: int) -> np.ndarray:
    out = _expected_state(t + 1.0 / fps)
    out[:, 2] += PLAN_LIFT
    out[:, 10] += PLAN_LIFT
    return out


def _same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(quat_to_matrix(a) - quat_to_matrix(b)).max())


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_round_trip_two_cameras_depth_mask(
    tmp_path: Path, make_bag: Callable[..., Path], storage: str, fmt: str
) -> None:
    bags = [
        make_bag(storage=storage, cameras=("top", "angle"), depth=True, mask=True, frames=12),
        make_bag(
            storage=storage,
            compress=True,
            raw=True,
            cameras=("top", "angle"),
            depth=True,
            mask=True,
            frames=9,
        ),
    ]
    out = tmp_path / "ds"
    assert convert(*bags, "--out", out, "--format", fmt, "--workers", "2") == 0
    assert validate(out) == []
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == fmt
    assert info["total_episodes"] == 2
    assert info["total_frames"] == 21
    assert isinstance(info["fps"], int)
    assert info["fps"] == 30
    keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    assert keys == [
        f"observation.{kind}.{cam}" for cam in ("top", "angle") for kind in ("images", "depth", "mask")
    ]
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "av1"
    assert info["features"]["observation.state"]["names"][:8] == [
        "left_x",
        "left_y",
        "left_z",
        "left_qx",
        "left_qy",
        "left_qz",
        "left_qw",
        "left_gripper",
    ]

    report = json.loads((out / "meta/conversion.json").read_text())
    for episode in report["episodes"]:
        assert episode["sync"]["streams"]["action.left.pose"]["fallback"] == 1

    reader = ClipReader(out, ClipConfig(frames=3))
    assert len(reader) == (12 - 3) + (9 - 3)
    for i in (0, len(reader) - 1):
        clip = reader[i]
        frames = clip["frame_index"]
        t = frames / 30.0
        np.testing.assert_allclose(clip["timestamp"], t, atol=1e-6)
        state, action = clip["observation.state"], clip["action"]
        want = _expected_state(t)
        np.testing.assert_allclose(
            state[:, [0, 1, 2, 7, 8, 9, 10, 15]], want[:, [0, 1, 2, 7, 8, 9, 10, 15]], atol=2e-4
        )
        assert _same_rotation(state[:, 3:7], want[:, 3:7]) < 1e-4
        want_action = _expected_action(t, 30)
        # a plan is used once received: the first, stamped t_0, arrives 1 ms after frame 0, so
        # frame 0 falls back to the next state (no lift)
        want_action[np.ix_(frames == 0, [2, 10])] -= PLAN_LIFT
        np.testing.assert_allclose(
            action[:, [0, 1, 2, 7, 8, 10]], want_action[:, [0, 1, 2, 7, 8, 10]], atol=2e-4
        )
        assert _same_rotation(action[:, 11:15], want_action[:, 11:15]) < 1e-4
        for c, cam in enumerate(("top", "angle")):
            grey = clip[f"observation.images.{cam}"].reshape(len(frames), -1).mean(axis=1)
            np.testing.assert_allclose(grey, [frame_value(int(f), c) for f in frames], atol=3)
            depth = clip[f"observation.depth.{cam}"].mean(axis=(1, 2))
            np.testing.assert_allclose(depth, (500 + 10 * frames) / 1000.0, atol=2.5 * 2.0 / 255)
            rows = clip[f"observation.mask.{cam}"][:, :, 0].sum(axis=1)
            np.testing.assert_array_equal(rows, frames % 48 + 1)
        assert clip["task"] == "pick up the cube"
        poses = clip["plan.poses"]
        assert poses.shape == (2, 4, 4, 4)
        np.testing.assert_allclose(poses[0, :, :3, 3], state[:, :3], atol=1e-6)


def test_one_camera_without_optional_streams(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    bag = make_bag(frames=6)
    out = tmp_path / "ds"
    assert convert(bag, "--out", out, "--config", write_config(ONE_CAMERA), "--vcodec", "h264") == 0
    assert validate(out) == []
    info = json.loads((out / "meta/info.json").read_text())
    assert [k for k, f in info["features"].items() if f["dtype"] == "video"] == ["observation.images.top"]
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "h264"
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert table.column_names == [
        "observation.state",
        "action",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ]


def test_v30_layout_and_metadata_columns(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    bags = [make_bag(frames=5), make_bag(frames=7, instruction="stack the cubes")]
    out = tmp_path / "ds"
    assert convert(*bags, "--out", out, "--config", write_config(ONE_CAMERA)) == 0
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["length"] for r in rows] == [5, 7]
    assert [(r["dataset_from_index"], r["dataset_to_index"]) for r in rows] == [(0, 5), (5, 12)]
    assert rows[1]["videos/observation.images.top/from_timestamp"] == pytest.approx(5 / 30)
    assert rows[1]["videos/observation.images.top/to_timestamp"] == pytest.approx(12 / 30)
    assert np.asarray(rows[0]["stats/observation.images.top/mean"]).shape == (3, 1, 1)
    assert "stats/observation.state/q50" in rows[0]
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pylist() == [
        {"task_index": 0, "__index_level_0__": "pick up the cube"},
        {"task_index": 1, "__index_level_0__": "stack the cubes"},
    ]
    assert b"pandas" in tasks.schema.metadata
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.column("task_index").to_pylist() == [0] * 5 + [1] * 7
    assert data.column("index").to_pylist() == list(range(12))
    stats = json.loads((out / "meta/stats.json").read_text())
    assert stats["index"]["max"] == [11]
    assert stats["index"]["count"] == [12]
    assert sorted(stats["observation.state"]) == sorted(
        ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
    )


def test_v21_layout(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    bags = [make_bag(frames=5), make_bag(frames=4)]
    out = tmp_path / "ds"
    assert convert(*bags, "--out", out, "--format", "v2.1", "--config", write_config(ONE_CAMERA)) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert info["total_videos"] == 2
    assert info["total_chunks"] == 1
    assert (out / "videos/chunk-000/observation.images.top/episode_000001.mp4").exists()
    episodes = [json.loads(x) for x in (out / "meta/episodes.jsonl").read_text().splitlines()]
    assert episodes == [
        {"episode_index": 0, "tasks": ["pick up the cube"], "length": 5},
        {"episode_index": 1, "tasks": ["pick up the cube"], "length": 4},
    ]
    stats = [json.loads(x) for x in (out / "meta/episodes_stats.jsonl").read_text().splitlines()]
    assert set(stats[1]["stats"]["observation.state"]) == {"min", "max", "mean", "std", "count"}
    assert stats[1]["stats"]["index"]["min"] == [5]
    table = pq.read_table(out / "data/chunk-000/episode_000001.parquet")
    assert table.column("timestamp").type == "float"
    assert b"huggingface" in table.schema.metadata


def test_split_by_marker_and_by_gap(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    from dreamx_phi_ros.lerobot.synthetic import TS

    marker = TS.types["std_msgs/msg/String"](data="next")
    bag = make_bag(frames=20, extra=[("/episode_marker", "std_msgs/msg/String", 0.3, marker)])
    out = tmp_path / "marker"
    cfg = write_config(ONE_CAMERA + "episodes: {split: marker}\n")
    assert convert(bag, "--out", out, "--config", cfg) == 0
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["length"] for r in rows] == [10, 10]  # frames 0..9 up to 0.3 s, 10..19 after

    gap_bag = make_bag(frames=30, drop_frames=tuple(range(10, 20)))
    out = tmp_path / "gap"
    cfg = write_config(ONE_CAMERA + "episodes: {split: gap, gap_s: 0.2}\n")
    assert convert(gap_bag, "--out", out, "--config", cfg) == 0
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["length"] for r in rows] == [10, 10]
    assert validate(out) == []


STRICT_TOP = """
cameras:
  top:
    image: {topics: [/observation/top/image/compressed], max_age_s: 0.05}
"""


def test_stale_frames_skip_split_fill(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    # frames 12..17 missing: nearest ages 1, 2, 3, 3, 2, 1 periods; > 0.05 s for frames 13..16
    bag = make_bag(frames=30, drop_frames=tuple(range(12, 18)))
    out = tmp_path / "skip"
    assert convert(bag, "--out", out, "--config", write_config(STRICT_TOP)) == 2
    err = capsys.readouterr().err
    assert "4 of 30 frames have a stale required stream (first at frame 13" in err
    assert "observation.images.top 4 frame(s)" in err
    assert "set on_stale: split or fill" in err
    assert not out.exists()
    # the bag's only piece was skipped, so nothing is left to resume: the advised rerun into the
    # same --out needs no --resume (and a --resume would refuse the changed topic map)
    assert not (tmp_path / "skip.parts").exists()

    assert convert(bag, "--out", out, "--config", write_config(STRICT_TOP + "on_stale: split\n")) == 0
    report = json.loads((out / "meta/conversion.json").read_text())
    assert [e["length"] for e in report["episodes"]] == [13, 13]
    assert report["episodes"][0]["sync"]["dropped_frames"] == 4
    assert validate(out) == []

    out = tmp_path / "fill"
    assert convert(bag, "--out", out, "--config", write_config(STRICT_TOP + "on_stale: fill\n")) == 0
    report = json.loads((out / "meta/conversion.json").read_text())
    assert [e["length"] for e in report["episodes"]] == [30]
    assert report["episodes"][0]["sync"]["stale_frames"] == 4
    top = report["episodes"][0]["sync"]["streams"]["observation.images.top"]
    assert top["stale"] == 4
    assert top["held"] == 6  # frames 12-14 re-use message 11; 16-18 re-use message 18
    assert top["max_age_s"] == pytest.approx(0.1, abs=1e-3)


def test_resume_reuses_finished_bags(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    from dreamx_phi_ros.lerobot.convert import _fingerprint

    cfg = write_config(ONE_CAMERA)
    bags = [make_bag(frames=5), make_bag(frames=6)]
    out = tmp_path / "ds"
    assert convert(bags[0], "--out", out, "--config", cfg, "--keep-parts") == 0
    stage = out.with_name("ds.parts") / f"bag-{_fingerprint(bags[0])}"
    before = (stage / "result.json").stat().st_mtime_ns
    assert convert(*bags, "--out", out, "--config", cfg) == 2  # exists, no --resume
    assert convert(*bags, "--out", out, "--config", cfg, "--resume", "--keep-parts") == 0
    assert (stage / "result.json").stat().st_mtime_ns == before  # staged bag re-used
    info = json.loads((out / "meta/info.json").read_text())
    assert info["total_episodes"] == 2
    assert info["total_frames"] == 11
    assert validate(out) == []
    assert convert(*bags, "--out", out, "--config", cfg, "--resume") == 0
    assert not out.with_name("ds.parts").exists()


def test_resume_refuses_to_drop_bags_and_converts_a_repeated_bag_once(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    cfg = write_config(ONE_CAMERA)
    first, second = make_bag(frames=5), make_bag(frames=6)
    out = tmp_path / "ds"
    assert convert(first, first, "--out", out, "--config", cfg, "--keep-parts") == 0
    captured = capsys.readouterr()
    assert f"{first} is given twice; it is converted once" in captured.err
    assert "converted 1/1 bag(s) -> 1 episode(s)" in captured.out  # the bag, not the names given
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 1
    # only the new bag: the dataset would lose the first one
    assert convert(second, "--out", out, "--config", cfg, "--resume") == 2
    err = capsys.readouterr().err
    assert f"1 bag(s) it holds are not among them: {first}; give them again" in err
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 1
    # both, in the other order: the first bag's stage is re-used whatever its position
    assert convert(second, first, "--out", out, "--config", cfg, "--resume") == 0
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 2


def test_interrupted_assembly_leaves_dataset_intact(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dreamx_phi_ros.lerobot import writer_v30

    cfg = write_config(ONE_CAMERA)
    bags = [make_bag(frames=5), make_bag(frames=6)]
    out = tmp_path / "ds"
    assert convert(bags[0], "--out", out, "--config", cfg, "--keep-parts") == 0
    info = (out / "meta/info.json").read_text()

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(writer_v30, "write", interrupted)
    assert convert(*bags, "--out", out, "--config", cfg, "--resume") == 130
    assert (out / "meta/info.json").read_text() == info
    assert validate(out) == []
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("ds")) == [
        "ds",
        "ds.parts",
    ]
    monkeypatch.undo()
    assert convert(*bags, "--out", out, "--config", cfg, "--resume") == 0
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 2


# Demonstration episodes only: a candidate-plan set holds one start observation, not an episode.
SAMPLE_BAGS = sorted(p for p in (Path(__file__).parents[2] / "bags").glob("*")
                     if p.is_dir() and not p.name.endswith("_candidates"))


@pytest.mark.slow
@pytest.mark.skipif(not SAMPLE_BAGS, reason="no sample bags in bags/ yet (the simulator writes them)")
@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_sample_bags_convert_and_validate(tmp_path: Path, fmt: str) -> None:
    out = tmp_path / "ds"
    assert convert(*SAMPLE_BAGS, "--out", out, "--format", fmt, "--workers", "2") == 0
    assert validate(out) == []
    assert len(ClipReader(out, ClipConfig(frames=2)).episodes) == len(SAMPLE_BAGS)
    reader = ClipReader(out, ClipConfig(frames=4))
    clip = reader[0]
    assert clip["observation.state"].shape == (5, 16)
    assert clip["task"]


def test_action_falls_back_to_next_state_without_plans(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    bag = make_bag(frames=8, plans=False)
    out = tmp_path / "ds"
    assert convert(bag, "--out", out, "--config", write_config(ONE_CAMERA + "plan_period_s: 0.1\n")) == 0
    report = json.loads((out / "meta/conversion.json").read_text())
    streams = report["episodes"][0]["sync"]["streams"]
    assert streams["action.left.pose"]["fallback"] == 8
    assert streams["action.right.gripper"]["fallback"] == 8
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    state = np.asarray(table.column("observation.state").to_pylist())
    action = np.asarray(table.column("action").to_pylist())
    np.testing.assert_allclose(action[:-1], state[1:], atol=1e-6)  # the next state
    np.testing.assert_allclose(action[-1], state[-1], atol=1e-6)  # the last frame: its own


def test_extra_numeric_feature_values(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    from dreamx_phi_ros.lerobot.synthetic import TS

    def effort(k: int) -> object:
        return TS.types["std_msgs/msg/Float64MultiArray"](
            layout=TS.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
            data=np.array([float(k), 10.0 * k]),
        )

    extra = [("/effort", "std_msgs/msg/Float64MultiArray", k / 30, effort(k)) for k in range(8)]
    cfg = write_config(
        ONE_CAMERA + "extras:\n  observation.effort:\n    stream: {topics: [/effort], stamp: receive, "
        "policy: hold}\n    field: data\n    names: [a, b]\n"
    )
    out = tmp_path / "ds"
    assert convert(make_bag(frames=8, extra=extra), "--out", out, "--config", cfg) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.effort"] == {"dtype": "float32", "shape": [2], "names": ["a", "b"]}
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    values = np.asarray(table.column("observation.effort").to_pylist())
    # the effort stream (received 1 ms after each camera frame) is required, so the grid starts at
    # its first message: frame k holds message k, and the 8th camera frame is past the grid end
    np.testing.assert_allclose(values[:, 0], np.arange(7))
    np.testing.assert_allclose(values[:, 1], 10 * values[:, 0])
    assert validate(out) == []


def test_v30_file_rollover(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dreamx_phi_ros.lerobot import writer_v30

    monkeypatch.setattr(writer_v30, "DATA_FILE_MB", 1e-6)  # every episode starts a new file
    monkeypatch.setattr(writer_v30, "VIDEO_FILE_MB", 1e-6)
    bags = [make_bag(frames=5), make_bag(frames=6), make_bag(frames=4)]
    out = tmp_path / "ds"
    assert convert(*bags, "--out", out, "--config", write_config(ONE_CAMERA)) == 0
    assert validate(out) == []
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["data/file_index"] for r in rows] == [0, 1, 2]
    assert [r["videos/observation.images.top/file_index"] for r in rows] == [0, 1, 2]
    assert [r["videos/observation.images.top/from_timestamp"] for r in rows] == [0.0, 0.0, 0.0]
    clip = ClipReader(out, ClipConfig(frames=2))[-1]
    grey = clip["observation.images.top"].reshape(3, -1).mean(axis=1)
    np.testing.assert_allclose(grey, [frame_value(int(f), 0) for f in clip["frame_index"]], atol=3)


def test_run_killed_during_the_swap_is_recovered(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    cfg = write_config(ONE_CAMERA)
    bag = make_bag(frames=5)
    out = tmp_path / "ds"
    assert convert(bag, "--out", out, "--config", cfg) == 0
    out.rename(tmp_path / "ds.old-12345")  # killed after moving the old dataset aside
    (tmp_path / "ds.tmp-12345").mkdir()  # and a half-written new one
    assert convert(bag, "--out", out, "--config", cfg, "--resume") == 0
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("ds")) == ["ds"]
    assert validate(out) == []


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_one_value_extra_is_a_plain_column(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path], fmt: str
) -> None:
    from dreamx_phi_ros.lerobot.synthetic import TS

    extra = [("/probe", "std_msgs/msg/Float64", k / 30, TS.types["std_msgs/msg/Float64"](data=0.5 * k))
             for k in range(8)]
    cfg = write_config(ONE_CAMERA + "extras:\n  observation.probe:\n    stream: {topics: [/probe], "
                       "stamp: receive, policy: hold}\n    field: data\n")
    out = tmp_path / "ds"
    assert convert(make_bag(frames=8, extra=extra), "--out", out, "--format", fmt, "--config", cfg) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.probe"]["shape"] == [1]
    table = pq.read_table(next((out / "data").glob("*/*.parquet")))
    # shape [1] is a datasets.Value: a plain float32 column, as lerobot writes and reads it
    assert table.schema.field("observation.probe").type == "float"
    hf = json.loads(table.schema.metadata[b"huggingface"])["info"]["features"]["observation.probe"]
    assert hf == {"dtype": "float32", "_type": "Value"}
    np.testing.assert_allclose(table.column("observation.probe").to_numpy(), 0.5 * np.arange(7))
    assert validate(out) == []


PLAN_SIDE = ONE_CAMERA + "plan_period_s: 0.1\n"


def test_plan_is_used_from_its_receive_time(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    from dreamx_phi_ros.lerobot.synthetic import TS, _header, _pose

    stamp, received = 0.3, 0.5  # computed for 0.3 s (pose 0), received at 0.5 s
    extra = []
    for a, arm in enumerate(("left", "right")):
        poses = []
        for j in range(10):
            v = pose_at(stamp + j * 0.1, a)
            v[2] += PLAN_LIFT
            poses.append(_pose(v))
        msg = TS.types["geometry_msgs/msg/PoseArray"](header=_header(round((100 + stamp) * 1e9)), poses=poses)
        extra.append((f"/plan/{arm}", "geometry_msgs/msg/PoseArray", received - 0.001, msg))  # recv 0.5 s
    out = tmp_path / "ds"
    assert convert(make_bag(frames=30, plans=False, extra=extra), "--out", out, "--config",
                   write_config(PLAN_SIDE)) == 0
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    action = np.asarray(table.column("action").to_pylist())
    t = np.arange(30) / 30
    want = _expected_state(t + 1 / 30)
    want[15:, 2] += PLAN_LIFT  # frame 15 (0.5 s) is the first at or after the plan's receive time
    want[-1, 7] = gripper_at(t[-1], 0)  # no gripper plan: the last frame takes its own opening
    np.testing.assert_allclose(action[:, [0, 1, 2, 7]], want[:, [0, 1, 2, 7]], atol=2e-4)
    report = json.loads((out / "meta/conversion.json").read_text())
    assert report["episodes"][0]["sync"]["streams"]["action.left.pose"]["fallback"] == 15


def test_gripper_plan_points_are_at_their_time_from_start(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    from dreamx_phi_ros.lerobot.synthetic import TS, _header

    offset = 0.05  # tells planned openings from the observed ones
    points = [  # the first point one period after the stamp, as some planners send them
        TS.types["trajectory_msgs/msg/JointTrajectoryPoint"](
            positions=np.array([gripper_at(dt, 0) + offset, gripper_at(dt, 1) + offset]),
            velocities=np.zeros(0), accelerations=np.zeros(0), effort=np.zeros(0),
            time_from_start=TS.types["builtin_interfaces/msg/Duration"](sec=0, nanosec=round(dt * 1e9)),
        )
        for dt in 0.1 * np.arange(1, 11)
    ]
    msg = TS.types["trajectory_msgs/msg/JointTrajectory"](
        header=_header(round(100 * 1e9)), joint_names=["left", "right"], points=points)
    out = tmp_path / "ds"
    bag = make_bag(frames=8, plans=False, extra=[("/plan/gripper", "trajectory_msgs/msg/JointTrajectory", -0.01, msg)])
    assert convert(bag, "--out", out, "--config", write_config(PLAN_SIDE)) == 0
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    action = np.asarray(table.column("action").to_pylist())
    t = np.arange(8) / 30
    want = np.array([gripper_at(tk + 1 / 30, 0) for tk in t])
    covered = t + 1 / 30 >= 0.1 - 1e-9  # before the first point: the observed state
    want[covered] += offset
    np.testing.assert_allclose(action[:, 7], want, atol=2e-4)
    report = json.loads((out / "meta/conversion.json").read_text())
    assert report["episodes"][0]["sync"]["streams"]["action.left.gripper"]["fallback"] == 2
