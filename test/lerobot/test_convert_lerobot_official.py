"""Load the converter's output with the official ``LeRobotDataset`` when lerobot is importable.

lerobot is not a CI dependency (it needs its own environment: lerobot --no-deps, torchcodec, ffmpeg):
without it this test is skipped and says so. lerobot 0.3.x reads v2.1, 0.4.x reads v3.0. To run it,
put that environment's packages behind this project's, e.g.
``python -c "import sys; sys.path.append('<lerobot venv>/lib/python3.11/site-packages'); import pytest;
sys.exit(pytest.main(['test/lerobot/test_convert_lerobot_official.py']))"``.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from convert_helpers import ONE_CAMERA, convert

from dreamx_phi_ros.lerobot.synthetic import TS

HAVE_LEROBOT = importlib.util.find_spec("lerobot") is not None

EXTRAS = """
extras:
  observation.effort:
    stream: {topics: [/effort], stamp: receive, policy: hold, required: false}
    field: data
    names: [a, b]
  observation.probe:
    stream: {topics: [/probe], stamp: receive, policy: hold}
    field: data
"""


def _extras(frames: int) -> list[tuple[str, str, float, object]]:
    """A 2-value and a 1-value extra, one message per camera frame (frame k holds message k)."""
    out: list[tuple[str, str, float, object]] = []
    for k in range(-1, frames + 1):
        t = (k - 0.5) / 30
        effort = TS.types["std_msgs/msg/Float64MultiArray"](
            layout=TS.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
            data=np.array([float(k), 10.0 * k]),
        )
        out.append(("/effort", "std_msgs/msg/Float64MultiArray", t, effort))
        out.append(("/probe", "std_msgs/msg/Float64", t, TS.types["std_msgs/msg/Float64"](data=0.5 * k)))
    return out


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
    bags = [
        make_bag(frames=8, depth=True, mask=True, extra=_extras(8)),
        make_bag(frames=6, depth=True, mask=True, raw=True, extra=_extras(6)),
    ]
    assert convert(*bags, "--out", root, "--format", fmt, "--config", write_config(ONE_CAMERA + EXTRAS)) == 0
    dataset = LeRobotDataset(repo_id="local/x", root=root)
    assert dataset.num_episodes == 2
    assert dataset.num_frames == 14
    for key in ("observation.depth.top", "observation.mask.top", "observation.effort", "observation.probe"):
        assert key in dataset.features
    for i in range(len(dataset)):  # decodes every frame: lerobot's timestamp checks run
        item = dataset[i]
        k = int(item["frame_index"])
        assert item["observation.images.top"].shape == (3, 48, 64)
        assert item["observation.depth.top"].shape == (3, 48, 64)
        assert item["observation.mask.top"].shape == (3, 48, 64)
        assert item["observation.state"].shape == (16,)
        np.testing.assert_allclose(item["observation.effort"].numpy(), [k, 10.0 * k])
        assert item["observation.probe"].numel() == 1
        assert float(item["observation.probe"]) == 0.5 * k
