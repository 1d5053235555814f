"""Recorded bags: round trip through rosbags and mcap, topic contract, stamps, determinism."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader

from dreamx_phi_ros.sim.bag import BagWriter
from dreamx_phi_ros.sim.config import BagConfig
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.messages import typestore
from dreamx_phi_ros.sim.record import EpisodeSummary
from msg_adapters.compressed import compressed_to_array
from msg_adapters.header import stamp_to_ns
from msg_adapters.image import image_to_array
from msg_adapters.joints import jointtrajectory_to_arrays
from msg_adapters.pose import posearray_to_matrices, posestamped_to_matrix
from test.sim.conftest import TINY_RENDER, record_short

EXPECTED_TYPES = {
    **{f"/observation/{cam}/{name}": kind for cam in ("top", "angle") for name, kind in [
        ("image/compressed", "sensor_msgs/msg/CompressedImage"),
        ("depth/compressed", "sensor_msgs/msg/CompressedImage"),
        ("mask", "sensor_msgs/msg/Image"),
        ("camera_info", "sensor_msgs/msg/CameraInfo"),
        ("pose", "geometry_msgs/msg/PoseStamped"),
    ]},
    "/observation/left_ee": "geometry_msgs/msg/PoseStamped",
    "/observation/right_ee": "geometry_msgs/msg/PoseStamped",
    "/observation/grippers": "sensor_msgs/msg/JointState",
    "/instruction": "std_msgs/msg/String",
    "/plan/left": "geometry_msgs/msg/PoseArray",
    "/plan/right": "geometry_msgs/msg/PoseArray",
    "/plan/gripper": "trajectory_msgs/msg/JointTrajectory",
}
STEPS = 13  # 1.2 s at 10 Hz, both ends included


def bag_info(path: Path) -> dict[str, Any]:
    info: dict[str, Any] = yaml.safe_load((path / "metadata.yaml").read_text())
    return info["rosbag2_bagfile_information"]  # type: ignore[no-any-return]


def read_all(path: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = {}
    store = typestore()
    with Reader(path) as reader:
        for conn, timestamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append(
                (timestamp, store.deserialize_cdr(raw, conn.msgtype)))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_topics_types_counts_and_monotonic_stamps(
        short_bags: dict[str, EpisodeSummary], storage: str) -> None:
    path = short_bags[storage].path
    with Reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    assert bag_info(path)["storage_identifier"] == storage
    assert types == EXPECTED_TYPES
    messages = read_all(path)
    for topic, items in messages.items():
        assert len(items) == STEPS, topic
        stamps = [t for t, _ in items]
        assert all(b > a for a, b in itertools.pairwise(stamps)), topic
        header = getattr(items[0][1], "header", None)
        if header is not None:  # log time = header stamp = simulation time
            assert [stamp_to_ns(m.header.stamp) for _, m in items] == stamps  # type: ignore[attr-defined]
    assert messages["/observation/left_ee"][-1][0] == 1_200_000_000


def test_message_contents(short_bags: dict[str, EpisodeSummary]) -> None:
    messages = read_all(short_bags["mcap"].path)
    _, image = messages["/observation/angle/image/compressed"][3]
    rgb = compressed_to_array(image)
    assert rgb.shape == (TINY_RENDER.height, TINY_RENDER.width, 3)
    _, depth_msg = messages["/observation/angle/depth/compressed"][3]
    assert depth_msg.format == "16UC1; png compressed"  # type: ignore[attr-defined]
    depth = compressed_to_array(depth_msg)
    assert depth.dtype == np.uint16
    assert 300 < np.median(depth[depth > 0]) < 2000  # the table is 0.3-2 m from the camera
    _, mask_msg = messages["/observation/angle/mask"][3]
    mask = image_to_array(mask_msg)
    assert set(np.unique(mask)) <= {0, 255}
    assert (mask == 255).any()
    _, info = messages["/observation/angle/camera_info"][3]
    k = np.asarray(info.k).reshape(3, 3)  # type: ignore[attr-defined]
    cam = posestamped_to_matrix(messages["/observation/angle/pose"][3][1])
    # The cube's mask centroid is where the intrinsics and extrinsics project the cube.
    _, plan_right = messages["/plan/right"][0]
    _, ee = messages["/observation/right_ee"][0]
    tcp = posestamped_to_matrix(ee)
    plan = posearray_to_matrices(plan_right)
    assert plan.shape == (17, 4, 4)
    assert np.linalg.norm(plan[0, :3, 3] - tcp[:3, 3]) < 1e-6  # plan pose 0 = the current TCP
    assert cam.shape == (4, 4)
    assert k[0, 0] > 0
    names, positions, times = jointtrajectory_to_arrays(messages["/plan/gripper"][0][1])
    assert list(names) == ["left", "right"]
    assert positions.shape == (17, 2)
    assert np.allclose(times, np.arange(17) * 0.1)
    _, grippers = messages["/observation/grippers"][0]
    assert list(grippers.name) == ["left", "right"]  # type: ignore[attr-defined]
    _, text = messages["/instruction"][0]
    assert "cube" in text.data  # type: ignore[attr-defined]


def test_mask_centroid_matches_projected_cube(short_bags: dict[str, EpisodeSummary]) -> None:
    """Intrinsics + camera pose project the cube onto its mask (the conventions agree)."""
    from dreamx_phi_ros.sim.config import SceneConfig
    from dreamx_phi_ros.sim.scene import load_scene
    from dreamx_phi_ros.sim.world import World

    messages = read_all(short_bags["mcap"].path)
    scene = SceneConfig()
    world = World(load_scene(scene), scene)
    world.reset(3)  # the fixture's seed; the cube has not moved at t = 0
    cube = world.body_pose("box")[0]
    for cam in ("top", "angle"):
        k = np.asarray(messages[f"/observation/{cam}/camera_info"][0][1].k).reshape(3, 3)  # type: ignore[attr-defined]
        pose = posestamped_to_matrix(messages[f"/observation/{cam}/pose"][0][1])
        in_cam = np.linalg.inv(pose) @ np.append(cube, 1.0)
        u, v, w = k @ in_cam[:3]
        mask = image_to_array(messages[f"/observation/{cam}/mask"][0][1])
        rows, cols = np.nonzero(mask)
        assert abs(u / w - cols.mean()) < 1.5, cam
        assert abs(v / w - rows.mean()) < 1.5, cam


def test_mcap_reader_reads_the_bag(short_bags: dict[str, EpisodeSummary]) -> None:
    from mcap.reader import make_reader

    path = short_bags["mcap"].path
    (mcap_file,) = path.glob("*.mcap")
    counts: dict[str, int] = {}
    store = typestore()
    with mcap_file.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            assert channel.message_encoding == "cdr"
            assert EXPECTED_TYPES[channel.topic] == schema.name
            store.deserialize_cdr(message.data, schema.name)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert counts == dict.fromkeys(EXPECTED_TYPES, STEPS)
    assert "rosbag2" in metadata


def test_custom_data_records_outcome(short_bags: dict[str, EpisodeSummary]) -> None:
    custom = bag_info(short_bags["mcap"].path)["custom_data"]
    assert custom["dreamx.task"] == "transfer_cube"
    assert custom["dreamx.seed"] == "3"
    assert custom["dreamx.success"] == "false"  # 1.2 s is too short to hand the cube over
    assert json.loads(custom["dreamx.config"])["record"]["record_every"] == 5


def test_same_seed_same_bag(tmp_path: Path, short_bags: dict[str, EpisodeSummary]) -> None:
    first = short_bags["mcap"].path
    again = record_short(tmp_path / first.name)  # same name: the name is stored in the file
    (a,), (b,) = first.glob("*.mcap"), again.path.glob("*.mcap")
    assert a.read_bytes() == b.read_bytes()
    other = record_short(tmp_path / "other", seed=4)
    assert read_all(other.path)["/observation/angle/mask"][0][1].data.tobytes() != \
        read_all(first)["/observation/angle/mask"][0][1].data.tobytes()  # type: ignore[attr-defined]


def test_raw_transports(tmp_path: Path) -> None:
    summary = record_short(tmp_path / "raw", bag=BagConfig(image_transport="raw",
                                                           depth_transport="raw"))
    messages = read_all(summary.path)
    rgb = image_to_array(messages["/observation/top/image"][0][1])
    depth = image_to_array(messages["/observation/top/depth"][0][1])
    assert rgb.shape == (48, 64, 3)
    assert depth.dtype == np.uint16
    assert "/observation/top/image/compressed" not in messages


def test_existing_output_is_refused(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    with pytest.raises(SimError, match="exists already"):
        BagWriter(tmp_path / "taken")
    with pytest.raises(SimError, match="does not exist"):
        BagWriter(tmp_path / "missing" / "bag")


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"), BagWriter(tmp_path / "bag"):
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_topics_are_recorded_with_the_qos_they_are_published_with(tmp_path: Path) -> None:
    from rosbags.interfaces import QosDurability

    string = typestore().types["std_msgs/msg/String"]
    with BagWriter(tmp_path / "bag") as bag:
        bag.write("/instruction", "std_msgs/msg/String", 1, string(data="go"))
        bag.write("/observation/x", "std_msgs/msg/String", 2, string(data="x"))
    with Reader(tmp_path / "bag") as reader:
        offered = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    # `ros2 bag play` offers what was recorded: the latched instruction reaches a late
    # transient-local subscriber such as the predictor's
    (instruction,) = offered["/instruction"]
    assert (instruction.durability, instruction.depth) == (QosDurability.TRANSIENT_LOCAL, 1)
    (other,) = offered["/observation/x"]
    assert other.durability == QosDurability.VOLATILE


def test_a_message_of_the_wrong_type_is_named_and_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(SimError, match="topic /x: the message is not a valid std_msgs/msg/String"), \
            BagWriter(tmp_path / "bag") as bag:
        bag.write("/x", "std_msgs/msg/String", 1, np.zeros(3))
    assert list(tmp_path.iterdir()) == []
