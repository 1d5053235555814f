"""Load the converter's output with the official ``LeRobotDataset`` when lerobot is importable.

lerobot is not a CI dependency (it needs its own environment: lerobot --no-deps, torchcodec, ffmpeg):
without it this test is skipped and says so. lerobot 0.3.x reads v2.1, 0.4.x reads v3.0.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path

import pytest
from convert_helpers import ONE_CAMERA, convert

HAVE_LEROBOT = importlib.util.find_spec("lerobot") is not None


@pytest.mark.skipif(
    not HAVE_LEROBOT,
    reason="lerobot is not importable here (optional, not a CI "
    "dependency); install it in a separate venv to run this check",
)
def test_lerobot_dataset_reads_every_frame(
    tmp_path: Path,
    make_bag: Callable[..., Path],
    write_config: Callable[[str], Path],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from importlib.metadata import version

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fmt = "v2.1" if version("lerobot").startswith("0.3") else "v3.0"
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = tmp_path / "local" / "x"
    bags = [make_bag(frames=8, depth=True, mask=True), make_bag(frames=6)]
    config = write_config(ONE_CAMERA.replace("required: false", "required: false"))
    assert convert(*bags, "--out", root, "--format", fmt, "--config", config) == 0
    dataset = LeRobotDataset(repo_id="local/x", root=root)
    assert dataset.num_episodes == 2
    assert dataset.num_frames == 14
    for i in range(len(dataset)):  # decodes every frame: lerobot's timestamp checks run
        item = dataset[i]
        assert item["observation.images.top"].shape == (3, 48, 64)
        assert item["observation.state"].shape == (16,)
