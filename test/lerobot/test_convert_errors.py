"""Every error case of the converter ends in a clear message (pinned here), never a traceback."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import yaml
from convert_helpers import ONE_CAMERA, convert
from rosbags.rosbag2 import StoragePlugin, Writer

from dreamx_phi_ros.lerobot.episode import convert_bag
from dreamx_phi_ros.lerobot.errors import BagError, ConfigError, ConvertError
from dreamx_phi_ros.lerobot.synthetic import TS
from dreamx_phi_ros.lerobot.topics import load_topic_map, topic_map_from_dict
from dreamx_phi_ros.lerobot.video import VideoConfig


def _convert_one(bag: Path, tmp_path: Path, config: Path | None = None) -> dict[str, object]:
    topic_map = load_topic_map(config) if config else topic_map_from_dict(yaml.safe_load(ONE_CAMERA))
    return convert_bag(bag, tmp_path / "stage", topic_map, VideoConfig(), "v3.0", {})


def _storage_file(bag: Path) -> Path:
    return next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))


def test_misspelled_topic_lists_what_the_bag_has(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    bag = make_bag(frames=4)
    cfg = write_config("cameras:\n  top:\n    image: [/observation/top/imag/compressed]\n")
    with pytest.raises(BagError) as info:
        _convert_one(bag, tmp_path, cfg)
    message = str(info.value)
    assert "observation.images.top needs topic /observation/top/imag/compressed" in message
    assert "but the bag does not have it (did you mean /observation/top/image/compressed?)." in message
    assert "The bag has: /instruction, /observation/grippers," in message
    assert "Fix the topic names with --config topics.yaml." in message


def test_missing_required_topic_skips_the_bag_with_exit_status(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    good = make_bag(frames=4)
    bad = make_bag(frames=4, cameras=("angle",))
    out = tmp_path / "ds"
    assert convert(good, bad, "--out", out, "--config", write_config(ONE_CAMERA)) == 1
    err = capsys.readouterr().err
    assert f"skipped: {bad}: observation.images.top needs topic" in err
    assert out.exists()


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_truncated_bag(tmp_path: Path, make_bag: Callable[..., Path], storage: str) -> None:
    bag = make_bag(frames=10, storage=storage)
    data = _storage_file(bag).read_bytes()
    _storage_file(bag).write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=r"not a readable rosbag2 recording \(truncated or corrupt"):
        _convert_one(bag, tmp_path)


def test_corrupt_message_data(tmp_path: Path, make_bag: Callable[..., Path]) -> None:
    bag = make_bag(frames=10)
    data = bytearray(_storage_file(bag).read_bytes())
    middle = len(data) // 2
    data[middle : middle + 3000] = b"\xff" * 3000
    _storage_file(bag).write_bytes(bytes(data))
    with pytest.raises(BagError, match=r"corrupt"):
        _convert_one(bag, tmp_path)


def test_empty_bag(tmp_path: Path) -> None:
    path = tmp_path / "empty"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection(
            "/observation/top/image/compressed", "sensor_msgs/msg/CompressedImage", typestore=TS
        )
    with pytest.raises(BagError, match=r"empty: the bag is empty \(no messages\)"):
        _convert_one(path, tmp_path)


def test_no_such_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert convert(tmp_path / "nope", "--out", tmp_path / "ds") == 2
    err = capsys.readouterr().err
    assert "nope: no such bag" in err
    assert "no episode could be converted" in err
    # nothing was staged, so nothing is left to resume: a rerun needs no --resume
    assert not (tmp_path / "ds.parts").exists()
    assert convert(tmp_path / "nope", "--out", tmp_path / "ds") == 2
    assert "--resume" not in capsys.readouterr().err


def test_a_folder_of_bags_says_to_pass_the_bags(
    tmp_path: Path, make_bag: Callable[..., Path], capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "bags").mkdir()
    make_bag("bags/a", frames=4)
    make_bag("bags/b", frames=4)
    assert convert(tmp_path / "bags", "--out", tmp_path / "ds") == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'bags'} is a folder of 2 bag(s) (a, b), not a bag: pass the bags " in err
    assert "truncated or corrupt" not in err


def test_a_candidate_set_is_skipped_as_such(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    good = make_bag(frames=4)
    cands = make_bag("seed0002_candidates", frames=4)
    meta = cands / "metadata.yaml"
    info = yaml.safe_load(meta.read_text(encoding="utf-8"))
    info["rosbag2_bagfile_information"]["custom_data"] = {"dreamx.kind": "candidates"}
    meta.write_text(yaml.safe_dump(info), encoding="utf-8")
    out = tmp_path / "ds"
    assert convert(good, cands, "--out", out, "--config", write_config(ONE_CAMERA)) == 1
    captured = capsys.readouterr()
    assert f"skipped: {cands}: a candidate set (`dreamx-phi sim candidates`" in captured.err
    assert "converted 1/2 bag(s) -> 1 episode(s)" in captured.out


def test_the_summary_counts_the_bags_that_gave_an_episode(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    good = make_bag(frames=4)
    small = make_bag(frames=4, size=(24, 32))  # read and staged, then left out for its size
    out = tmp_path / "ds"
    cfg = write_config(ONE_CAMERA)
    assert convert(good, f"{good}/", small, "--out", out, "--config", cfg) == 1
    captured = capsys.readouterr()
    assert f"skipped: {small} (episode-000): image size differs" in captured.err
    assert "converted 1/2 bag(s) -> 1 episode(s)" in captured.out


def test_non_monotonic_stamps(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    def probe(t_ns: int) -> object:
        header = TS.types["std_msgs/msg/Header"](
            stamp=TS.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
            frame_id="world",
        )
        return TS.types["geometry_msgs/msg/PointStamped"](
            header=header, point=TS.types["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0)
        )

    stamps = [100.00, 100.05, 100.02, 100.10, 100.15]  # the third goes back in time
    extra = [  # received in this order, 40 ms apart
        ("/probe", "geometry_msgs/msg/PointStamped", 0.04 * k, probe(round(s * 1e9)))
        for k, s in enumerate(stamps)
    ]
    bag = make_bag(frames=6, extra=extra)
    cfg = write_config(ONE_CAMERA + "extras:\n  observation.probe: {stream: [/probe], field: point.x}\n")
    with pytest.raises(BagError) as info:
        _convert_one(bag, tmp_path, cfg)
    assert str(info.value).startswith(
        "non-monotonic header stamps on /probe: message 2 is stamped 100.020000000 s, before "
        "message 1 at 100.050000000 s (1 backward step(s)); use stamp: receive"
    )


def test_extra_numeric_topic_is_exported(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    msg = TS.types["std_msgs/msg/Float64MultiArray"](
        layout=TS.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
        data=__import__("numpy").array([1.0, 2.0]),
    )
    extra = [("/effort", "std_msgs/msg/Float64MultiArray", t / 30, msg) for t in range(-1, 8)]
    bag = make_bag(frames=6, extra=extra)
    cfg = write_config(
        ONE_CAMERA + "extras:\n  observation.effort:\n    stream: {topics: [/effort], stamp: "
        "receive, policy: hold}\n    field: data\n    names: [a, b]\n"
    )
    result = _convert_one(bag, tmp_path, cfg)
    assert result["skipped"] == []


def test_image_size_changes_mid_episode(tmp_path: Path, make_bag: Callable[..., Path]) -> None:
    bag = make_bag(frames=8, resize_at=5, raw=True)
    with pytest.raises(
        BagError,
        match=r"image size changes mid-episode on /observation/top/image: "
        r"frame 5 of episode piece 0 is 24x32, the episode started "
        r"at 48x64",
    ):
        _convert_one(bag, tmp_path)


def test_unknown_encoding(tmp_path: Path, make_bag: Callable[..., Path]) -> None:
    bag = make_bag(frames=4, raw=True, raw_encoding="yuv422_yuy2")
    with pytest.raises(
        BagError,
        match=r"bag1: /observation/top/image: message 0: Image.encoding 'yuv422_yuy2' is not "
        r"supported; expected one of \['16UC1'",
    ):
        _convert_one(bag, tmp_path)


def test_odd_image_size(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    bag = make_bag(frames=4, size=(47, 64))
    with pytest.raises(ConfigError, match=r"image size 64x47: yuv420p video needs an even width"):
        _convert_one(bag, tmp_path)
    good = make_bag(frames=4)
    assert convert(bag, good, "--out", tmp_path / "ds", "--config", write_config(ONE_CAMERA)) == 1
    # the skip names the bag, though the encoder's message does not
    assert f"skipped: {bag}: image size 64x47: yuv420p video needs" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"fsp": 30}, r"top level: unknown key\(s\) \['fsp'\]; expected some of \["),
        ({"fps": 0}, r"fps=0: expected an integer frame rate in \[1, 1000\]"),
        ({"fps": 2.5}, r"fps=2.5: expected int"),
        ({"on_stale": "drop"}, r"on_stale='drop': expected one of \('skip', 'split', 'fill'\)"),
        (
            {"cameras": {"top": {"image": {"topics": ["/a"], "policy": "cubic"}}}},
            r"cameras.top.image: policy='cubic': expected one of \('hold', 'nearest', 'linear'\)",
        ),
        (
            {"cameras": {"top": {"image": {"topics": ["/a"], "policy": "linear"}}}},
            r"image.policy='linear': images are not interpolated",
        ),
        (
            {"cameras": {"top": {"image": ["relative/topic"]}}},
            r"topics=\('relative/topic',\): expected a non-empty list of absolute topic names",
        ),
        ({"episodes": {"split": "time"}}, r"split='time': expected one of"),
        ({"extras": {"action": {"stream": ["/x"], "field": "data"}}}, r"extras key 'action'"),
    ],
)
def test_topic_map_errors(data: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        topic_map_from_dict(data)


def test_topic_map_file_errors(tmp_path: Path, write_config: Callable[[str], Path]) -> None:
    with pytest.raises(ConfigError, match=r"topics.yaml: not valid YAML"):
        load_topic_map(write_config("fps: [30\n"))
    with pytest.raises(ConfigError, match=r"missing.yaml: cannot read the topic map"):
        load_topic_map(tmp_path / "missing.yaml")
    assert load_topic_map(write_config("fps: 15\n")).fps == 15


def test_existing_output_needs_resume(
    tmp_path: Path, make_bag: Callable[..., Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    assert convert(make_bag(frames=4), "--out", out) == 2
    assert (
        "ds exists; pass --resume to continue a conversion into it, or choose another --out"
        in capsys.readouterr().err
    )


def test_bag_of_another_image_size_is_skipped(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    small, big = make_bag(frames=4), make_bag(frames=4, size=(96, 128))
    assert convert(small, big, "--out", tmp_path / "ds", "--config", write_config(ONE_CAMERA)) == 1
    assert (
        f"skipped: {big} (episode-000): image size differs from the dataset's (set by {small}): "
        "observation.images.top 96x128 (dataset: 48x64); convert bags of another size into another "
        "dataset" in capsys.readouterr().err
    )


def _effort(values: list[float]) -> object:
    import numpy as np

    return TS.types["std_msgs/msg/Float64MultiArray"](
        layout=TS.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.array(values)
    )


OPTIONAL_EFFORT = ONE_CAMERA + (
    "extras:\n  observation.effort:\n    stream: {topics: [/effort], stamp: receive, policy: hold, "
    "required: false}\n    field: data\n"
)


@pytest.mark.parametrize("first", ["with", "without"])
def test_optional_extra_missing_from_a_bag_is_left_out_and_said(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
    first: str,
) -> None:
    import json

    effort = [("/effort", "std_msgs/msg/Float64MultiArray", k / 30 - 0.01, _effort([1.0])) for k in range(6)]
    bags = {"with": make_bag("with", frames=5, extra=effort), "without": make_bag("without", frames=5)}
    order = [bags[first], bags["with" if first == "without" else "without"]]
    out = tmp_path / "ds"
    # decided over every bag, as depth and mask: whatever the order, the feature is left out
    assert convert(*order, "--out", out, "--config", write_config(OPTIONAL_EFFORT)) == 0
    note = (
        f"optional feature observation.effort is not exported: {bags['without']} has no /effort (a "
        "dataset has one feature set; convert these bags into another dataset to keep it)"
    )
    assert note in capsys.readouterr().err
    info = json.loads((out / "meta/info.json").read_text())
    assert "observation.effort" not in info["features"]
    assert info["total_episodes"] == 2
    assert json.loads((out / "meta/conversion.json").read_text())["not_exported"] == [note]
    from dreamx_phi_ros.lerobot.validate import validate

    assert validate(out) == []


def test_optional_extra_is_checked_for_staleness_and_the_window(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    def effort(frames: range) -> list[tuple[str, str, float, object]]:
        return [("/effort", "std_msgs/msg/Float64MultiArray", k / 30, _effort([float(k)])) for k in frames]

    full = make_bag(frames=8, extra=effort(range(-1, 8)))
    gap = make_bag(frames=8, extra=[*effort(range(-1, 3)), *effort(range(7, 9))])  # none for frames 3-6
    assert convert(full, gap, "--out", tmp_path / "ds", "--config", write_config(OPTIONAL_EFFORT)) == 1
    err = capsys.readouterr().err
    assert (
        f"skipped: {gap} episode window 0: 2 of 8 frames have a stale required stream (first at frame 6"
        in err
    )
    assert "observation.effort 2 frame(s) (max age 0.166 s > 0.100 s)" in err

    marker = TS.types["std_msgs/msg/String"](data="next")
    split = make_bag(
        frames=20, extra=[*effort(range(-1, 9)), ("/episode_marker", "std_msgs/msg/String", 0.3, marker)]
    )
    cfg = write_config(OPTIONAL_EFFORT + "episodes: {split: marker}\n")
    assert convert(split, "--out", tmp_path / "marker", "--config", cfg) == 1
    assert (
        f"skipped: {split} episode window 1: no messages on observation.effort in this window"
        in capsys.readouterr().err
    )


def test_extra_names_must_match_its_values(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    from dreamx_phi_ros.lerobot.layout import build_features

    extra = [("/effort", "std_msgs/msg/Float64MultiArray", t / 30, _effort([1.0, 2.0])) for t in range(-1, 8)]
    cfg = write_config(
        ONE_CAMERA + "extras:\n  observation.effort:\n    stream: {topics: [/effort], stamp: receive, "
        "policy: hold}\n    field: data\n    names: [a, b, c]\n"
    )
    with pytest.raises(
        BagError,
        match=r"observation.effort on /effort: 3 names \['a', 'b', 'c'\] for 2 value\(s\) of field "
        r"'data' per message; give one name per value",
    ):
        _convert_one(make_bag(frames=6, extra=extra), tmp_path, cfg)
    with pytest.raises(ConvertError, match=r"extras 'x': 1 names \['a'\] for 2 value\(s\) per frame"):
        build_features([], {}, ["s"], {"x": ["a"]}, {"x": 2})


def test_the_report_keeps_each_bags_custom_data(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    import json

    seeded, plain = make_bag("seeded", frames=4), make_bag("plain", frames=4)
    meta = seeded / "metadata.yaml"
    info = yaml.safe_load(meta.read_text(encoding="utf-8"))
    info["rosbag2_bagfile_information"]["custom_data"] = {"dreamx.seed": "90003"}
    meta.write_text(yaml.safe_dump(info), encoding="utf-8")
    out = tmp_path / "ds"
    assert convert(seeded, plain, "--out", out, "--config", write_config(ONE_CAMERA)) == 0
    report = json.loads((out / "meta" / "conversion.json").read_text())
    by_bag = {Path(b["bag"]).name: b for b in report["bags"]}
    assert by_bag["seeded"]["custom_data"] == {"dreamx.seed": "90003"}
    assert "custom_data" not in by_bag["plain"]


def test_a_bad_pose_or_plan_names_its_message_and_the_pose_in_it(
    tmp_path: Path, make_bag: Callable[..., Path]
) -> None:
    import numpy as np

    from dreamx_phi_ros.lerobot.synthetic import _header, _pose, pose_at

    def stamped(t: float, v: np.ndarray) -> tuple[str, str, float, object]:
        msg = TS.types["geometry_msgs/msg/PoseStamped"](header=_header(round((100 + t) * 1e9)), pose=_pose(v))
        return ("/observation/left_ee", "geometry_msgs/msg/PoseStamped", t, msg)

    nan_position = np.array([np.nan, 0.1, 0.3, 0.0, 0.0, 0.0, 1.0])
    bag = make_bag(frames=10, extra=[stamped(0.2005, nan_position)])
    with pytest.raises(BagError) as info:
        _convert_one(bag, tmp_path)
    assert str(info.value) == (  # the 14th message on the topic, after 13 at 60 Hz
        "/observation/left_ee message 13 (stamp 100.200500000 s) pose: position has a NaN or "
        "infinite component [nan, 0.1, 0.3]; expected finite metres"
    )

    poses = [_pose(pose_at(0.3, 0)) for _ in range(10)]
    long = pose_at(0.3, 0)
    long[3:] = [0.0, 0.0, 0.0, 2.0]
    poses[7] = _pose(long)
    plan = TS.types["geometry_msgs/msg/PoseArray"](header=_header(round(100.3e9)), poses=poses)
    bag = make_bag(frames=10, extra=[("/plan/left", "geometry_msgs/msg/PoseArray", 0.3, plan)])
    with pytest.raises(BagError) as info:
        _convert_one(bag, tmp_path)
    assert str(info.value) == (  # the synthetic plans come every 0.25 s: this is the third
        "/plan/left message 2 (received 100.301000000 s) pose 7: orientation has norm 2; "
        "expected a unit quaternion (|norm - 1| <= 0.001)"
    )


def test_a_message_that_does_not_decode_is_named_by_its_index_on_the_topic(
    tmp_path: Path, make_bag: Callable[..., Path]
) -> None:
    import numpy as np

    from dreamx_phi_ros.lerobot.synthetic import _header

    short = TS.types["sensor_msgs/msg/JointState"](
        header=_header(round(100.1005e9)), name=["left", "right"], position=np.array([0.5]),
        velocity=np.zeros(0), effort=np.zeros(0),
    )
    bag = make_bag(frames=10, extra=[("/observation/grippers", "sensor_msgs/msg/JointState", 0.1005, short)])
    with pytest.raises(BagError) as info:
        _convert_one(bag, tmp_path)
    assert str(info.value) == (  # after 7 messages at 60 Hz (t = 0 .. 0.1 s)
        f"{bag}: /observation/grippers: message 7: JointState.position has 1 values; expected 2 "
        "(one per name ['left', 'right'])"
    )
    from dreamx_phi_ros.lerobot.bag import Bag

    with Bag(bag) as opened, pytest.raises(
        BagError, match=r"message 5 on /observation/grippers \(sensor_msgs/msg/JointState\) does not deserialise"
    ):
        opened.deserialize(b"\x00\x01\x00\x00", "/observation/grippers", 5)


def test_a_topic_of_another_message_type_is_refused_by_name(
    tmp_path: Path, make_bag: Callable[..., Path], write_config: Callable[[str], Path]
) -> None:
    bag = make_bag(frames=6)
    cfg = write_config(ONE_CAMERA + "grippers: [/observation/left_ee]\n")
    with pytest.raises(BagError) as info:
        _convert_one(bag, tmp_path, cfg)
    assert str(info.value) == (
        f"{bag}: grippers reads /observation/left_ee as sensor_msgs/msg/JointState, but the bag "
        "records it as geometry_msgs/msg/PoseStamped; map grippers to a topic of that type with "
        "--config topics.yaml"
    )
    cfg = write_config("cameras:\n  top:\n    image: [/observation/grippers]\n")
    with pytest.raises(BagError, match=r"observation.images.top reads /observation/grippers as "
                       r"sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage, but the bag records "
                       r"it as sensor_msgs/msg/JointState"):
        _convert_one(bag, tmp_path, cfg)


def test_a_gripper_opening_outside_0_1_is_refused_by_name(
    tmp_path: Path, make_bag: Callable[..., Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    from dreamx_phi_ros.lerobot import synthetic

    monkeypatch.setattr(synthetic, "gripper_at", lambda t, arm: 1.4 if arm == 1 else 0.5)  # radians
    bag = make_bag(frames=4)
    with pytest.raises(BagError, match=r"observation.state right_gripper from /observation/grippers: "
                                       r"opening 1.4 at frame 0 \(.*4 frame\(s\) outside \[0, 1\].*"
                                       r"expected 0 \(closed\) to 1 \(open\)"):
        _convert_one(bag, tmp_path)
