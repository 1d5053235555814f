"""The sample bags in bags/: present, small, on the contract, and reproducible from the README."""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml
from rosbags.rosbag2 import Reader

from dreamx_phi_ros.cli import main

BAGS = Path(__file__).resolve().parents[2] / "bags"
DEMOS = ["transfer_cube_clean_seed0000", "transfer_cube_randomised_seed0001",
         "insertion_clean_seed0000", "insertion_randomised_seed0001"]
CANDIDATES = "transfer_cube_clean_seed0002_candidates"


def custom(path: Path) -> dict[str, str]:
    info: dict[str, Any] = yaml.safe_load((path / "metadata.yaml").read_text())
    return info["rosbag2_bagfile_information"]["custom_data"]  # type: ignore[no-any-return]


def messages(path: Path) -> list[tuple[str, int, bytes]]:
    with Reader(path) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def readme_commands() -> list[list[str]]:
    lines = (BAGS / "README.md").read_text().splitlines()
    return [shlex.split(line)[1:] for line in lines if line.startswith("dreamx-phi sim ")]


def test_sample_bags_are_small_and_complete() -> None:
    total = sum(f.stat().st_size for f in BAGS.rglob("*") if f.is_file())
    assert total < 30e6
    names = sorted(p.name for p in BAGS.iterdir() if p.is_dir())
    assert names == sorted([*DEMOS, CANDIDATES])
    assert len(readme_commands()) == 5


@pytest.mark.parametrize("name", DEMOS)
def test_demo_bags_succeed_on_the_contract(name: str) -> None:
    path = BAGS / name
    meta = custom(path)
    assert meta["dreamx.success"] == "true"
    assert meta["dreamx.variant"] == name.split("_seed")[0].rsplit("_", 1)[1]
    with Reader(path) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert reader.message_count == 81 * len(topics)  # 8 s at 10 Hz, both ends
    assert topics["/observation/angle/image/compressed"] == "sensor_msgs/msg/CompressedImage"
    assert topics["/plan/gripper"] == "trajectory_msgs/msg/JointTrajectory"


def test_candidate_bag_outcomes() -> None:
    done = {c["kind"]: c["success"] for c in json.loads(custom(BAGS / CANDIDATES)
                                                         ["dreamx.candidates"])}
    assert done["nominal"] is True
    assert done["wrong_arm"] is False


@pytest.mark.slow
def test_readme_commands_reproduce_the_bags(tmp_path: Path) -> None:
    for args in readme_commands():
        out = args.index("--out")
        assert main([*args[:out + 1], str(tmp_path), *args[out + 2:]]) == 0
    for bag in [*DEMOS, CANDIDATES]:
        assert messages(tmp_path / bag) == messages(BAGS / bag), bag
        (ours,) = (tmp_path / bag).glob("*.mcap")
        (shipped,) = (BAGS / bag).glob("*.mcap")
        assert ours.read_bytes() == shipped.read_bytes(), bag
