"""`bench.camera_motion`: rotation angles against hand values, and the fixed sample-bag cameras."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench import camera_motion

BAGS = Path(__file__).resolve().parents[2] / "bags"


def test_rotation_between_quaternions_against_hand_values() -> None:
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    half = np.radians(30.0) / 2  # 30 deg about z, xyzw
    about_z = np.array([0.0, 0.0, np.sin(half), np.cos(half)])
    got = camera_motion.rotation_deg(np.stack([identity, about_z, -about_z]), identity)
    assert got == pytest.approx([0.0, 30.0, 30.0], abs=1e-6)  # q and -q are one rotation


def test_the_sample_bags_cameras_are_fixed(capsys: pytest.CaptureFixture[str]) -> None:
    assert camera_motion.main([str(BAGS / "transfer_cube_clean_seed0000")]) == 0
    lines = capsys.readouterr().out.splitlines()
    summary = [line for line in lines if line.startswith(("angle:", "top:"))]
    assert len(summary) == 2
    assert all("turns 0.0-0.0°" in line for line in summary)


def test_a_missing_bag_folder_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        camera_motion.main([str(tmp_path / "missing")])


def test_a_folder_that_is_no_bag_is_refused_before_any_bag_is_read(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        camera_motion.main([str(BAGS / "transfer_cube_clean_seed0000"), str(tmp_path)])
    assert exit_.value.code == 2
    out, err = capsys.readouterr()
    assert out == ""  # no row of the first bag, no header
    assert f"{tmp_path} is not a rosbag2 folder (no metadata.yaml)" in err
