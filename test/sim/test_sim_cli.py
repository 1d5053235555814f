"""`dreamx-phi sim ...` end to end: bags named by task/variant/seed, errors as one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from rosbags.rosbag2 import Reader

from dreamx_phi_ros.cli import main

TINY = ["--height", "32", "--width", "48", "--cameras", "angle"]


def test_record_two_randomised_episodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", "record", "--task", "insertion", "--variant", "randomised", "--episodes",
                 "2", "--seed", "5", "--record-every", "50", "--storage", "sqlite3",
                 "--out", str(tmp_path), *TINY])
    assert code == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["insertion_randomised_seed0005", "insertion_randomised_seed0006"]
    assert list((tmp_path / names[0]).glob("*.db3"))
    with Reader(tmp_path / names[0]) as reader:
        assert reader.message_count > 0
    assert "recorded 2 insertion (randomised) episodes" in capsys.readouterr().out


def test_candidates_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", "candidates", "--task", "transfer_cube", "--seed", "2", "--kinds",
                 "nominal", "wrong_arm", "--out", str(tmp_path), *TINY])
    assert code == 0
    bag = tmp_path / "transfer_cube_clean_seed0002_candidates"
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    out = capsys.readouterr().out
    assert "2 candidates, 1 successful" in out
    done = json.loads(info["custom_data"]["dreamx.candidates"])
    assert [c["success"] for c in done] == [True, False]


def test_existing_bag_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "transfer_cube_clean_seed0000").mkdir()
    code = main(["sim", "record", "--out", str(tmp_path), "--record-every", "50", *TINY])
    assert code == 2
    assert "exists already" in capsys.readouterr().err


def test_bad_size_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "record", "--out", str(tmp_path), "--height", "4"]) == 2
    assert "height=4 is not valid" in capsys.readouterr().err


def test_an_output_path_that_is_a_file_is_one_line(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("")
    assert main(["sim", "record", "--task", "transfer_cube", "--episodes", "1",
                 "--out", str(tmp_path / "file")]) == 2
    assert "dreamx-phi sim: error: [Errno 17] File exists" in capsys.readouterr().err


def test_selfcheck_refuses_a_negative_seed(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["selfcheck", "--seed", "-1"])
    assert exit_info.value.code == 2
    assert "'-1': expected a non-negative integer" in capsys.readouterr().err
