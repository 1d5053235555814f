"""Unit tests of the converter's pieces: sync policies, statistics, validation, the clip reader."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from convert_helpers import ONE_CAMERA, convert

from dreamx_phi_ros.lerobot import stats, sync
from dreamx_phi_ros.lerobot.errors import BagError, ConfigError, DatasetError
from dreamx_phi_ros.lerobot.reader import ClipConfig, ClipReader
from dreamx_phi_ros.lerobot.validate import validate

S = 1_000_000_000


def test_select_policies() -> None:
    stamps = np.array([0, 100, 200, 300]) * 1_000_000  # 0, 0.1, 0.2, 0.3 s
    grid = np.array([0, 40, 60, 100, 250, 400]) * 1_000_000
    hold = sync.select(stamps, grid, "hold")
    np.testing.assert_array_equal(hold.lo, [0, 0, 0, 1, 2, 3])
    np.testing.assert_allclose(hold.age_s, [0, 0.04, 0.06, 0, 0.05, 0.1])
    near = sync.select(stamps, grid, "nearest")
    np.testing.assert_array_equal(near.lo, [0, 0, 1, 1, 2, 3])
    lin = sync.select(stamps, grid, "linear")
    np.testing.assert_array_equal(lin.lo, [0, 0, 0, 1, 2, 3])
    np.testing.assert_array_equal(lin.hi, [0, 1, 1, 1, 3, 3])
    np.testing.assert_allclose(lin.weight, [0, 0.4, 0.6, 0, 0.5, 0])
    values = np.array([[0.0], [1.0], [2.0], [3.0]])
    np.testing.assert_allclose(sync.apply(values, lin)[:, 0], [0, 0.4, 0.6, 1, 2.5, 3])
    before = sync.select(stamps + 50_000_000, grid[:1], "hold")
    assert np.isinf(before.age_s[0])


def test_slerp_halfway_and_shortest_path() -> None:
    q0 = np.array([[0.0, 0.0, 0.0, 1.0]])
    q1 = np.array([[0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]])  # 90 deg about z
    mid = sync.slerp(q0, q1, np.array([0.5]))
    np.testing.assert_allclose(mid, [[0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)]], atol=1e-12)
    flipped = sync.slerp(q0, -q1, np.array([0.5]))  # same rotation, other sign
    np.testing.assert_allclose(np.abs(flipped), np.abs(mid), atol=1e-12)


def test_report_counts() -> None:
    stamps = np.array([0, 10, 20, 30, 40, 50]) * 10_000_000
    grid = np.array([0, 20, 20, 50]) * 10_000_000
    sel = sync.select(stamps, grid, "nearest")
    rep = sync.report("/t", "nearest", stamps, grid, sel, max_age_s=0.2)
    assert (rep.messages, rep.held, rep.dropped, rep.stale) == (6, 1, 3, 0)


def test_non_monotonic_and_duplicates() -> None:
    keep = sync.check_monotonic(np.array([1, 2, 2, 3]), "/t", "header")
    np.testing.assert_array_equal(keep, [0, 2, 3])  # the last of equal stamps wins
    with pytest.raises(BagError, match=r"non-monotonic receive stamps on /t: message 2"):
        sync.check_monotonic(np.array([1, 3, 2]), "/t", "receive")



def test_messages_left_out_for_an_equal_stamp_are_counted(
    tmp_path: Path, make_bag: Callable[..., Path]
) -> None:
    import yaml

    from dreamx_phi_ros.lerobot.episode import convert_bag
    from dreamx_phi_ros.lerobot.synthetic import image_msg
    from dreamx_phi_ros.lerobot.topics import topic_map_from_dict
    from dreamx_phi_ros.lerobot.video import VideoConfig

    stamps = np.array([0, 10, 10, 20, 30]) * 10_000_000
    keep = sync.check_monotonic(stamps, "/t", "header")
    grid = np.array([0, 10, 20]) * 10_000_000
    sel = sync.select(stamps[keep], grid, "nearest")
    rep = sync.report("/t", "nearest", stamps[keep], grid, sel, 0.2, np.delete(stamps, keep))
    assert (rep.messages, rep.dropped, rep.duplicates) == (3, 0, 1)

    # a camera message sent twice with the same header stamp (the second is the one used)
    again = image_msg(np.full((48, 64, 3), 7, np.uint8), round((100 + 4 / 30) * 1e9), raw=False)
    bag = make_bag(frames=8, extra=[("/observation/top/image/compressed", "sensor_msgs/msg/CompressedImage",
                                     4 / 30 + 0.001, again)])
    topic_map = topic_map_from_dict(yaml.safe_load(ONE_CAMERA))
    result = convert_bag(bag, tmp_path / "stage", topic_map, VideoConfig(), "v3.0", {})
    report = result["episodes"][0]["sync"]["streams"]["observation.images.top"]
    assert (report["messages"], report["duplicates"]) == (8, 1)
    assert result["episodes"][0]["sync"]["streams"]["left.pose"]["duplicates"] == 0

def test_sample_indices_as_lerobot() -> None:
    assert stats.estimate_num_samples(50) == 50
    assert stats.estimate_num_samples(1000) == 177
    assert stats.estimate_num_samples(20000) == 1681
    assert stats.sample_indices(5) == [0, 1, 2, 3, 4]
    idx = stats.sample_indices(1000)
    assert (len(idx), idx[0], idx[-1]) == (177, 0, 999)


def test_image_stats_from_counts_match_pixels() -> None:
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, size=(7, 3, 20, 30), dtype=np.uint8)
    for fmt in ("v2.1", "v3.0"):
        got = stats.image_stats(images, fmt)  # type: ignore[arg-type]
        pixels = images.transpose(0, 2, 3, 1).reshape(-1, 3).astype(np.float64)
        np.testing.assert_allclose(got["mean"][:, 0, 0], pixels.mean(0) / 255, rtol=1e-12)
        np.testing.assert_allclose(got["std"][:, 0, 0], pixels.std(0) / 255, rtol=1e-10)
        np.testing.assert_allclose(got["min"][:, 0, 0], pixels.min(0) / 255)
        assert got["count"].tolist() == [7]
        assert all(v.shape == (3, 1, 1) for k, v in got.items() if k != "count")
    ref = stats._running_quantile_stats(pixels)  # the histogram path over every pixel
    got = stats.image_stats(images, "v3.0")
    for key in stats.QUANTILE_KEYS:
        np.testing.assert_allclose(got[key][:, 0, 0], ref[key] / 255, atol=1e-9)
    np.testing.assert_allclose(got["q50"][:, 0, 0], np.median(pixels, 0) / 255, atol=2 / 255)


def test_vector_stats_shapes_and_aggregate() -> None:
    a = np.arange(12, dtype=np.float64).reshape(6, 2)
    b = np.arange(12, 20, dtype=np.float64).reshape(4, 2)
    sa, sb = stats.vector_stats(a, "v3.0"), stats.vector_stats(b, "v3.0")
    assert sa["mean"].shape == (2,)
    assert sorted(sa) == sorted([*stats.QUANTILE_KEYS, "min", "max", "mean", "std", "count"])
    scalar = stats.vector_stats(np.arange(5.0), "v2.1")
    assert scalar["mean"].shape == (1,)
    agg = stats.aggregate([{"x": sa}, {"x": sb}])["x"]
    both = np.concatenate([a, b])
    np.testing.assert_allclose(agg["mean"], both.mean(0))
    np.testing.assert_allclose(agg["std"], both.std(0))
    assert agg["count"].tolist() == [10]
    np.testing.assert_allclose(agg["max"], both.max(0))


@pytest.fixture
def dataset(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> Callable[[str], Path]:
    def build(fmt: str) -> Path:
        out = tmp_path / f"ds-{fmt}"
        bags = [make_bag(frames=6), make_bag(frames=5)]
        assert convert(*bags, "--out", out, "--format", fmt, "--config", write_config(ONE_CAMERA)) == 0
        return out

    return build


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_validate_finds_problems(dataset: Callable[[str], Path], fmt: str) -> None:
    root = dataset(fmt)
    assert validate(root) == []
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["total_frames"] = 12
    info_path.write_text(json.dumps(info))
    assert validate(root) == ["meta/info.json: total_frames is 12, expected 11"]
    info["total_frames"] = 11
    info_path.write_text(json.dumps(info))
    videos = sorted(root.glob("videos/**/*.mp4"))
    video = videos[0]
    other = videos[1] if fmt == "v2.1" else None
    if other is not None:  # a 5-frame video in place of the 6-frame one
        shutil.copyfile(other, video)
        assert any(
            "episode_000000.mp4 decodes to 5 frame(s), episode length is 6" in p for p in validate(root)
        )
    else:
        video.write_bytes(video.read_bytes()[:200])
        problems = validate(root)
        assert problems[0].startswith("episode 0 observation.images.top: ")
        assert problems[0].endswith("file-000.mp4: no video stream (truncated file?)")
    (root / "data/extra.parquet").write_bytes(b"")
    assert "unreferenced file data/extra.parquet" in validate(root, decode_videos=False)


def test_validate_v30_quantiles_optional_but_complete(dataset: Callable[[str], Path]) -> None:
    root = dataset("v3.0")
    path = root / "meta/stats.json"
    data = json.loads(path.read_text())
    for feature in data.values():  # as lerobot's own v2.1 -> v3.0 converter writes it
        for q in ("q01", "q10", "q50", "q90", "q99"):
            feature.pop(q)
    path.write_text(json.dumps(data))
    assert validate(root) == []
    data["action"]["q50"] = [0.0] * 16
    path.write_text(json.dumps(data))
    assert validate(root) == ["meta/stats.json: statistics of 'action' lack ['q01', 'q10', 'q90', 'q99']"]
    data["action"]["q50"] = [0.0] * 3
    data["action"].update({q: [0.0] * 16 for q in ("q01", "q10", "q90", "q99")})
    path.write_text(json.dumps(data))
    assert validate(root) == ["meta/stats.json: action/q50 has shape (3,), expected (16,)"]


def test_validate_cli(dataset: Callable[[str], Path], capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    root = dataset("v3.0")
    assert main(["validate", str(root)]) == 0
    assert "OK (v3.0, 2 episodes, 11 frames)" in capsys.readouterr().out
    (root / "meta/stats.json").unlink()
    assert main(["validate", str(root)]) == 1
    assert "missing stats.json" in capsys.readouterr().out


def test_validate_names_a_missing_folder_and_a_bag(tmp_path: Path) -> None:
    assert validate(tmp_path / "nope") == ["no such folder"]
    (tmp_path / "file").write_text("x")
    assert validate(tmp_path / "file")[0].startswith("not a folder")
    (tmp_path / "bag").mkdir()
    (tmp_path / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    assert validate(tmp_path / "bag") == [
        "a rosbag2 bag, not a LeRobot dataset: convert it first (dreamx-phi convert BAG --out "
        "DATASET)"]


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_clip_reader_rules(dataset: Callable[[str], Path], fmt: str) -> None:
    root = dataset(fmt)
    reader = ClipReader(root, ClipConfig(frames=2, stride=2))
    assert len(reader) == (6 - 4) + (5 - 4)  # clips never cross an episode boundary
    clip = reader[-1]
    assert clip["episode_index"] == 1
    np.testing.assert_array_equal(clip["frame_index"], [0, 2, 4])
    assert clip["observation.images.top"].shape == (3, 48, 64, 3)
    with pytest.raises(IndexError):
        reader[len(reader)]
    with pytest.raises(ConfigError, match=r"video_keys \['observation.images.side'\] not in"):
        ClipReader(root, ClipConfig(video_keys=("observation.images.side",)))
    with pytest.raises(DatasetError, match=r"no meta/info.json"):
        ClipReader(root / "nothing")


def test_clip_reader_v21_takes_episodes_by_their_index_not_their_line(dataset: Callable[[str], Path]) -> None:
    root = dataset("v2.1")
    config = ClipConfig(frames=4)
    before = ClipReader(root, config)
    clips = [before[i] for i in range(len(before))]
    path = root / "meta/episodes.jsonl"
    path.write_text("".join(line + "\n" for line in path.read_text().splitlines()[::-1]))
    after = ClipReader(root, config)  # lerobot's load_episodes sorts them by episode_index too
    assert after.clip_episodes() == before.clip_episodes() == [0, 0, 1]
    for i, clip in enumerate(clips):
        np.testing.assert_array_equal(after[i]["observation.state"], clip["observation.state"])
        np.testing.assert_array_equal(after[i]["observation.images.top"], clip["observation.images.top"])


def test_clip_reader_tolerance(dataset: Callable[[str], Path]) -> None:
    from dreamx_phi_ros.lerobot.video import decode_at

    root = dataset("v2.1")
    video = next(root.glob("videos/**/episode_000000.mp4"))
    frames = list(decode_at(video, [0.0, 2 / 30], tolerance_s=1e-4))
    assert [t for t, _ in frames] == [0.0, 2 / 30]
    with pytest.raises(DatasetError, match=r"no frame within 0.0001 s of 0.050000 s"):
        list(decode_at(video, [0.05], tolerance_s=1e-4))
    video.write_bytes(video.read_bytes()[:200])  # a damaged file names itself, as validate does
    with pytest.raises(DatasetError, match=r"episode_000000.mp4: video does not decode: "):
        ClipReader(root, ClipConfig(frames=2))[0]


@pytest.mark.parametrize("frame_id", ["", "w", "wor", "world", "world_x1", "a" * 13])
def test_cdr_fast_paths_match_deserialisation(frame_id: str) -> None:
    from dreamx_phi_ros.lerobot import decode
    from dreamx_phi_ros.lerobot.synthetic import TS, _header, _pose

    rng = np.random.default_rng(len(frame_id))
    header = _header(123_456_789, frame_id)
    header.frame_id = frame_id
    kind = "geometry_msgs/msg/PoseStamped"
    raw = TS.serialize_cdr(TS.types[kind](header=header, pose=_pose(rng.normal(size=7))), kind)
    np.testing.assert_array_equal(
        decode.cdr_posestamped7(raw), decode.posestamped7(TS.deserialize_cdr(raw, kind))
    )
    assert decode.header_stamp_ns(raw) == 123_456_789
    kind = "geometry_msgs/msg/PoseArray"
    for n in (0, 1, 3):
        msg = TS.types[kind](header=header, poses=[_pose(rng.normal(size=7)) for _ in range(n)])
        raw = TS.serialize_cdr(msg, kind)
        np.testing.assert_array_equal(
            decode.cdr_posearray7(raw), decode.posearray7(TS.deserialize_cdr(raw, kind))
        )
    kind = "trajectory_msgs/msg/JointTrajectory"
    for names, velocities in ((["left"], 0), (["left", "right"], 2), (["a", "bb", "ccc"], 3)):
        points = [
            TS.types["trajectory_msgs/msg/JointTrajectoryPoint"](
                positions=rng.normal(size=len(names)),
                velocities=np.zeros(velocities),
                accelerations=np.zeros(0),
                effort=np.ones(1),
                time_from_start=TS.types["builtin_interfaces/msg/Duration"](sec=k, nanosec=5 * k),
            )
            for k in range(3)
        ]
        raw = TS.serialize_cdr(TS.types[kind](header=header, joint_names=names, points=points), kind)
        fast = decode.cdr_jointtrajectory(raw)
        slow = decode.jointtrajectory(TS.deserialize_cdr(raw, kind))
        assert fast is not None
        assert fast[0] == slow[0]
        np.testing.assert_array_equal(fast[1], slow[1])
        np.testing.assert_array_equal(fast[2], slow[2])
    assert decode.cdr_posearray7(b"\x00\x00\x00\x00" + b"\x00" * 20) is None  # big-endian: no


def _mark_action_grippers(root: Path, *, positions: bool = False) -> None:
    """Give every row's commanded gripper openings a value of its own (0.2 + 0.01 * index), and
    with ``positions`` its commanded TCP x too (0.1 + 0.001 * index; the quaternions are kept)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        column = table.column("action").combine_chunks()
        action = column.flatten().to_numpy().reshape(len(column), -1).copy()
        index = table.column("index").to_numpy().astype(np.float32)
        action[:, 7] = 0.2 + 0.01 * index
        action[:, 15] = 0.3 + 0.01 * index
        if positions:
            action[:, 0] = 0.1 + 0.001 * index
            action[:, 8] = -0.1 - 0.001 * index
        values = pa.FixedSizeListArray.from_arrays(pa.array(action.ravel(), pa.float32()),
                                                   action.shape[1])
        table = table.set_column(table.column_names.index("action"), "action", values)
        pq.write_table(table, path)


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_clip_plans_take_the_commanded_gripper_for_each_frames_time(
    dataset: Callable[[str], Path], fmt: str
) -> None:
    root = dataset(fmt)
    _mark_action_grippers(root)
    reader = ClipReader(root, ClipConfig(frames=2, video_keys=()))
    starts = reader.clip_starts()
    for i, (_, start) in enumerate(starts):
        clip = reader[i]
        grips, action = clip["plan.grippers"], clip["action"][:, [7, 15]]
        assert grips.shape == (2, 3)
        # The command for frame k's time is the action row of frame k - 1 ...
        np.testing.assert_allclose(grips[:, 1:].T, action[:-1], atol=1e-6)
        # ... and frame 0 of an episode, which has no earlier row, takes its own.
        first = action[0] if start == 0 else reader[i - 1]["action"][0, [7, 15]]
        np.testing.assert_allclose(grips[:, 0], first, atol=1e-6)
    measured = ClipReader(root, ClipConfig(frames=2, video_keys=(), plan_gripper="state"))[0]
    np.testing.assert_allclose(measured["plan.grippers"].T,
                               measured["observation.state"][:, [7, 15]], atol=1e-6)
    assert not np.allclose(measured["plan.grippers"], reader[0]["plan.grippers"])
    with pytest.raises(ConfigError, match=r"plan_gripper='measured': expected 'action' or"):
        ClipConfig(plan_gripper="measured")  # type: ignore[arg-type]


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_clip_plans_take_the_commanded_poses_when_asked(dataset: Callable[[str], Path],
                                                         fmt: str) -> None:
    from dreamx_phi_ros.lerobot.reader import state_to_plan

    root = dataset(fmt)
    _mark_action_grippers(root, positions=True)
    measured = ClipReader(root, ClipConfig(frames=2, video_keys=()))
    commanded = ClipReader(root, ClipConfig(frames=2, video_keys=(), plan_poses="action"))
    starts = commanded.clip_starts()
    for i, (_, start) in enumerate(starts):
        clip, own = commanded[i], measured[i]
        poses, _ = state_to_plan(clip["action"], commanded.arms)
        assert clip["plan.poses"].shape == (2, 3, 4, 4)
        # The pose commanded for frame k's time is the action row of frame k - 1, as the
        # gripper's; frame 0 of an episode takes its own row.
        np.testing.assert_allclose(clip["plan.poses"][:, 1:], poses[:, :-1], atol=1e-6)
        if start == 0:
            np.testing.assert_allclose(clip["plan.poses"][:, 0], poses[:, 0], atol=1e-6)
        np.testing.assert_allclose(clip["plan.grippers"], own["plan.grippers"])
        np.testing.assert_allclose(own["plan.poses"],
                                   state_to_plan(own["observation.state"], measured.arms)[0])
        assert not np.allclose(clip["plan.poses"], own["plan.poses"])
    with pytest.raises(ConfigError, match=r"plan_poses='planned': expected 'action' or"):
        ClipConfig(plan_poses="planned")  # type: ignore[arg-type]


def test_slerp_keeps_w_non_negative() -> None:
    def yaw(deg: float) -> np.ndarray:
        half = np.radians(deg) / 2
        q = np.array([[0.0, 0.0, np.sin(half), np.cos(half)]])
        return q if q[0, 3] >= 0 else -q  # as recorded poses are normalised

    out = sync.slerp(yaw(179.0), yaw(181.0), np.array([0.75]))  # 180.5 deg: w < 0 before the flip
    assert out[0, 3] >= 0
    np.testing.assert_allclose(out, -np.array([[0.0, 0.0, np.sin(np.radians(90.25)),
                                                np.cos(np.radians(90.25))]]), atol=1e-12)


def test_jpeg_chroma_layouts_decode_to_the_same_colours() -> None:
    import cv2

    from dreamx_phi_ros.lerobot import decode
    from dreamx_phi_ros.lerobot.synthetic import TS
    from dreamx_phi_ros.lerobot.video import Picture

    rgb = np.zeros((48, 64, 3), np.uint8)  # flat patches: chroma subsampling changes nothing
    rgb[:, :32] = (250, 250, 250)
    rgb[:, 32:] = (5, 5, 5)
    rgb[24:, 16:48] = (200, 60, 30)
    decoded = {}
    for name in ("420", "422", "444"):
        sampling = getattr(cv2, f"IMWRITE_JPEG_SAMPLING_FACTOR_{name}")
        _, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                              [cv2.IMWRITE_JPEG_QUALITY, 100, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling])
        msg = TS.types["sensor_msgs/msg/CompressedImage"](
            header=TS.types["std_msgs/msg/Header"](
                stamp=TS.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="camera"),
            format="jpeg", data=buf.reshape(-1))
        planes = decode.jpeg_yuv420(msg)
        assert planes is not None
        decoded[name] = Picture(height=planes[0], width=planes[1], yuv=planes[2]).as_rgb().astype(int)
    inside = (slice(2, 22), slice(2, 30)), (slice(2, 22), slice(34, 62)), (slice(26, 46), slice(20, 44))
    for name, got in decoded.items():
        for rows, cols in inside:  # away from the patch edges, which JPEG and 4:2:0 blur
            assert np.abs(got[rows, cols] - rgb[rows, cols]).max() <= 3, f"{name} vs the source"
            assert np.abs(got[rows, cols] - decoded["420"][rows, cols]).max() <= 2, f"{name} vs 4:2:0"


def test_depth_32fc1_infinity_is_far_nan_is_no_reading() -> None:
    from dreamx_phi_ros.lerobot.episode import _to_picture
    from dreamx_phi_ros.lerobot.synthetic import TS

    depth = np.array([[np.nan, -np.inf, np.inf, 1.0, 5.0, 0.0]], dtype=np.float32).repeat(2, axis=0)
    msg = TS.types["sensor_msgs/msg/Image"](
        header=TS.types["std_msgs/msg/Header"](
            stamp=TS.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="camera"),
        height=2, width=6, encoding="32FC1", is_bigendian=0, step=24, data=depth.view(np.uint8).reshape(-1))
    picture = _to_picture("depth", msg, 2.0)
    assert picture.gray is not None
    # NaN and -Inf: no reading (0, like a 16UC1 zero); +Inf: beyond the range, the far end
    assert picture.gray[0].tolist() == [0, 0, 255, 128, 255, 0]


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_validate_reports_missing_metadata_fields(dataset: Callable[[str], Path], fmt: str) -> None:
    import pyarrow.parquet as pq

    root = dataset(fmt)
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    field = "chunks_size" if fmt == "v2.1" else "data_path"
    del info[field]
    info_path.write_text(json.dumps(info))
    assert validate(root) == [f"missing field {field!r} in meta/info.json"]
    info[field] = 1000 if fmt == "v2.1" else "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    del info["features"]["action"]["shape"]
    info_path.write_text(json.dumps(info))
    assert validate(root) == ["missing field 'shape' in meta/info.json feature 'action'"]
    info["features"]["action"]["shape"] = [16]
    info_path.write_text(json.dumps(info))
    assert validate(root) == []
    frames = info.pop("total_frames")  # a total is checked against the dataset's, named if missing
    info_path.write_text(json.dumps(info))
    assert validate(root) == ["missing field 'total_frames' in meta/info.json"]
    info["total_frames"] = frames + 1
    info_path.write_text(json.dumps(info))
    assert validate(root) == [f"meta/info.json: total_frames is {frames + 1}, expected {frames}"]
    info["total_frames"] = frames
    info_path.write_text(json.dumps(info))
    if fmt == "v2.1":
        path = root / "meta/episodes.jsonl"
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        del rows[1]["length"]
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        assert validate(root) == ["missing field 'length' in meta/episodes.jsonl line 2"]
    else:
        path = root / "meta/episodes/chunk-000/file-000.parquet"
        pq.write_table(pq.read_table(path).drop_columns(["dataset_from_index"]), path)
        assert validate(root) == [
            "missing field 'dataset_from_index' in meta/episodes/chunk-000/file-000.parquet row 0"
        ]


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_validate_reports_column_types_unlike_the_features(dataset: Callable[[str], Path], fmt: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = dataset(fmt)
    path = sorted(root.glob("data/*/*.parquet"))[0]
    table = pq.read_table(path)
    i = table.column_names.index("timestamp")  # shape [1]: a plain float32 column, as lerobot reads it
    listed = pa.FixedSizeListArray.from_arrays(table.column(i).combine_chunks(), 1)
    pq.write_table(table.set_column(i, "timestamp", listed).replace_schema_metadata(table.schema.metadata),
                   path)
    where = "episode 0 (data/chunk-000/episode_000000.parquet)" if fmt == "v2.1" else "data/chunk-000/file-000.parquet"
    assert validate(root, decode_videos=False) == [
        f"{where}: column 'timestamp' is fixed_size_list<element: float>[1], expected float (feature "
        "dtype float32, shape [1] in meta/info.json)"
    ]


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_validate_names_a_damaged_file_or_info_field_instead_of_raising(
    dataset: Callable[[str], Path], fmt: str
) -> None:
    root = dataset(fmt)
    info_path = root / "meta/info.json"
    good = info_path.read_text()

    def with_info(**changes: object) -> list[str]:
        info_path.write_text(json.dumps({**json.loads(good), **changes}))
        return validate(root, decode_videos=False)

    fields = "{episode_chunk}, {episode_index}" if fmt == "v2.1" else "{chunk_index}, {file_index}"
    assert with_info(data_path="data/{foo}.parquet") == [
        f"meta/info.json: data_path 'data/{{foo}}.parquet' is not a path template of {fields} (KeyError: 'foo')"
    ]
    assert with_info(video_path=None)[0].startswith("meta/info.json: video_path is None, expected a path template")
    assert with_info(fps="30") == ["meta/info.json: fps is '30', expected a positive number"]
    assert with_info(chunks_size=0) == ["meta/info.json: chunks_size is 0, expected a positive integer"]
    if fmt == "v3.0":  # read by lerobot's recorder and aggregate_datasets, not by its loader
        assert with_info(video_files_size_in_mb=None) == [
            "meta/info.json: video_files_size_in_mb is None, expected a positive number"
        ]
    info_path.write_text(good)
    data = sorted(root.glob("data/*/*.parquet"))[-1]
    data.write_bytes(data.read_bytes()[:100])
    problems = validate(root, decode_videos=False)
    episode = 1 if fmt == "v2.1" else 0
    assert len(problems) == 1
    assert problems[0].startswith(f"episode {episode}: {data.relative_to(root)}: not a readable parquet file: ")
    if fmt == "v2.1":
        stats_path = root / "meta/episodes_stats.jsonl"
        stats_path.write_text('{"episode_index": 0, "stats": 3}\n' + stats_path.read_text().splitlines()[1] + "\n")
        assert validate(root, decode_videos=False)[0] == (
            "meta/episodes_stats.jsonl episode 0: statistics are int 3, expected an object of features")
        (root / "meta/episodes.jsonl").write_text('{"episode_index": 0,\n')
        assert validate(root)[0].startswith("meta/episodes.jsonl line 1: not valid JSON: ")
    else:
        (root / "meta/tasks.parquet").write_bytes(b"PAR1")
        assert validate(root)[0].startswith("meta/tasks.parquet: not a readable parquet file: ")
        (root / "meta/episodes/chunk-000/file-000.parquet").write_bytes(b"")
        assert validate(root)[0].startswith(
            "meta/episodes/chunk-000/file-000.parquet: not a readable parquet file: ")


def test_validate_v30_finds_overlapping_episodes_and_rows_of_no_episode(dataset: Callable[[str], Path]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = dataset("v3.0")
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    good = pq.read_table(path)
    shifted = good
    for end in ("from_timestamp", "to_timestamp"):  # episode 1 one frame early: its frames fit the grid
        name = f"videos/observation.images.top/{end}"
        values = good.column(name).to_pylist()
        shifted = shifted.set_column(good.column_names.index(name), name, pa.array([values[0], values[1] - 1 / 30]))
    pq.write_table(shifted, path)
    assert validate(root) == [
        "videos/observation.images.top/chunk-000/file-000.mp4: episode 1 starts at 0.166667 s "
        "(from_timestamp), before episode 0 ends at 0.200000 s (to_timestamp): their frames overlap"
    ]
    pq.write_table(good, path)
    data = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    stray = table.slice(10, 1)  # a row of no episode (index 11), appended
    stray = stray.set_column(stray.column_names.index("index"), "index", pa.array([11], pa.int64()))
    pq.write_table(pa.concat_tables([table, stray]), data)
    assert validate(root, decode_videos=False) == ["data/chunk-000/file-000.parquet: 12 rows, its episodes have 11"]
    # episode 1's rows before episode 0's: each episode is whole and in order, but lerobot reads
    # frame i (and its delta_timestamps neighbours) from row i
    pq.write_table(pa.concat_tables([table.slice(6), table.slice(0, 6)]), data)
    assert validate(root, decode_videos=False) == [
        "data/: row 0 of the data files in path order has index 6, expected 0 (lerobot's loader reads "
        "frame i from row i)"
    ]


@pytest.mark.parametrize("fmt", ["v2.1", "v3.0"])
def test_validate_checks_each_frames_task_as_lerobot_reads_it(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path], fmt: str
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path / "ds"
    bags = [make_bag(frames=5, instruction="pick"), make_bag(frames=5, instruction="place")]
    assert convert(*bags, "--out", root, "--format", fmt, "--config", write_config(ONE_CAMERA)) == 0
    assert validate(root, decode_videos=False) == []
    if fmt == "v2.1":
        path = root / "meta/episodes.jsonl"
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        rows[0]["tasks"], rows[1]["tasks"] = rows[1]["tasks"], rows[0]["tasks"]
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        assert validate(root, decode_videos=False) == [
            f"episode {e} (data/chunk-000/episode_00000{e}.parquet): its frames' tasks (task_index) are "
            f"[{frames!r}], the episode's metadata lists [{listed!r}]"
            for e, frames, listed in ((0, "pick", "place"), (1, "place", "pick"))
        ]
        path = root / "meta/tasks.jsonl"
        path.write_text('{"task_index": 0, "task": "pick"}\n{"task_index": 2, "task": "place"}\n')
        assert validate(root, decode_videos=False)[0] == (
            "meta/tasks.jsonl: task_index [0, 2], expected 0..1, each once")
    else:  # the same mapping, rows swapped: lerobot 0.4 would give episode 0 the task "place"
        path = root / "meta/tasks.parquet"
        table = pq.read_table(path)
        pq.write_table(table.take(pa.array([1, 0])), path)
        assert validate(root, decode_videos=False)[:2] == [
            "meta/tasks.parquet: task_index [1, 0], expected 0..1 in row order (lerobot 0.4 reads the "
            "task of task_index i from row i)",
            "episode 0 (data/chunk-000/file-000.parquet): its frames' tasks (task_index) are ['place'], "
            "the episode's metadata lists ['pick']",
        ]


def test_episode_videos_concatenate_from_a_folder_with_a_quote_in_its_name(tmp_path: Path) -> None:
    from dreamx_phi_ros.lerobot.errors import ConvertError
    from dreamx_phi_ros.lerobot.video import VideoConfig, VideoEncoder, frame_times
    from dreamx_phi_ros.lerobot.writer_v30 import concatenate

    folder = tmp_path / "bob's data"
    folder.mkdir()
    parts = []
    for n in (3, 2):
        path = folder / f"episode{n}.mp4"
        with VideoEncoder(path, fps=30, width=16, height=16, config=VideoConfig()) as encoder:
            for _ in range(n):
                encoder.write(np.full((16, 16, 3), 100, np.uint8))
        parts.append(path)
    concatenate(parts, folder / "file-000.mp4")
    assert [round(t * 30, 6) for t in frame_times(folder / "file-000.mp4")] == [0, 1, 2, 3, 4]
    parts[1].write_bytes(b"not a video")
    with pytest.raises(ConvertError, match=r"file-001.mp4: the 2 episode videos \(.*episode3.mp4, \.\.\.\) "
                                           r"do not concatenate: "):
        concatenate(parts, folder / "file-001.mp4")


def test_a_stream_without_any_message_has_a_max_age_of_null_in_strict_json() -> None:
    import json
    from types import SimpleNamespace

    from dreamx_phi_ros.lerobot.convert import _episode_line
    from dreamx_phi_ros.lerobot.sync import StreamReport

    empty = StreamReport(topic="/t", policy="hold", messages=0, max_age_s=float("inf"), held=0,
                         interpolated=0, dropped=0, stale=3, duplicates=2)
    seen = StreamReport(topic="/u", policy="hold", messages=3, max_age_s=0.02, held=0,
                        interpolated=0, dropped=1, stale=0)
    streams = {"a": empty.to_dict(), "b": seen.to_dict()}
    text = json.dumps(streams, allow_nan=False)  # raised on Infinity before
    assert json.loads(text)["a"]["max_age_s"] is None
    staged = SimpleNamespace(meta={"sync": {"streams": json.loads(text)}}, bag="x/bag0", length=3)
    line = _episode_line(0, staged)
    assert "max age inf s (a)" in line
    assert "left out for an equal stamp 2" in line
