"""`bench.convert`'s encode-only limit encodes what the converter encoded; `bench/lerobot_load.py`
answers --help without lerobot."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from convert_helpers import convert

from bench.convert import _encode_limit, frame_pictures
from dreamx_phi_ros.lerobot.video import Picture, VideoConfig

MS = 1_000_000


def _pictures(n: int) -> list[Picture]:
    return [Picture.from_rgb(np.full((4, 4, 3), i, np.uint8)) for i in range(n)]


def _which(chosen: list[Picture], pictures: list[Picture]) -> list[int]:
    """The index of each chosen picture (by identity: a Picture compares arrays)."""
    return [next(i for i, q in enumerate(pictures) if q is p) for p in chosen]


def test_frame_pictures_holds_a_slow_camera_over_the_frames_it_spans() -> None:
    pictures = _pictures(3)
    grid = np.array([0, 33, 67, 100, 133, 167, 200]) * MS  # 30 fps over a 10 Hz camera
    stamps = [0, 100 * MS, 200 * MS]
    nearest = frame_pictures(stamps, pictures, grid, "nearest")
    assert _which(nearest, pictures) == [0, 0, 1, 1, 1, 2, 2]
    held = frame_pictures(stamps, pictures, grid, "hold")
    assert _which(held, pictures) == [0, 0, 0, 1, 1, 1, 2]
    # out of order, two at one stamp: ordered by stamp, the last received of equal stamps kept
    shuffled = frame_pictures([100 * MS, 0, 100 * MS], pictures, grid[:4], "nearest")
    assert _which(shuffled, pictures) == [1, 1, 2, 2]


def test_encode_limit_encodes_as_many_frames_as_the_converter_wrote(
        make_bag: Any, tmp_path: Path) -> None:
    # a 10 Hz camera on the 30 fps grid: each message is encoded three times by the converter
    bag = make_bag(cameras=("top", "angle"), camera_hz=10.0, frames=5)
    out = tmp_path / "ds"
    assert convert(bag, "--out", out, "--vcodec", "h264") == 0
    info = json.loads((out / "meta/info.json").read_text())
    videos = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    frames, seconds, _ = _encode_limit(out, VideoConfig(vcodec="h264"))
    assert frames == info["total_frames"] * len(videos) > 5 * len(videos)
    assert seconds > 0


def test_lerobot_load_answers_help_without_lerobot(capsys: pytest.CaptureFixture[str]) -> None:
    from bench.lerobot_load import main

    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    assert "<owner>/<name>" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "message"), [
    (["--count", "0"], "argument --count: 0: expected an int >= 1"),
    (["--frames", "1"], "--frames 1: expected an int >= 2"),
    (["--height", "-5"], "argument --height: -5: expected an int >= 1"),
    (["--workers", "0"], "argument --workers: 0: expected an int >= 1"),
    (["--encoder-threads", "0"], "argument --encoder-threads: 0: expected an int >= 1"),
])
def test_convert_bench_refuses_bad_sizes_before_writing_bags(
        argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    from bench.convert import main

    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_convert_bench_refuses_a_bag_that_is_no_folder(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bench.convert import main

    with pytest.raises(SystemExit) as exit_:
        main(["--bags", str(tmp_path / "missing")])
    assert exit_.value.code == 2
    assert f"--bags {tmp_path / 'missing'}: not a bag folder" in capsys.readouterr().err
