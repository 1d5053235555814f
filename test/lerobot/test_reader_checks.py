"""The clip reader's checks of a dataset's state and action layout, and its errors."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from convert_helpers import ONE_CAMERA, convert

from dreamx_phi_ros.lerobot.errors import DatasetError
from dreamx_phi_ros.lerobot.reader import ClipConfig, ClipReader


@pytest.fixture
def converted(tmp_path: Path, make_bag: Callable[..., Path],
              write_config: Callable[[str], Path]) -> Path:
    out = tmp_path / "ds"
    assert convert(make_bag(frames=6), "--out", out, "--format", "v3.0",
                   "--config", write_config(ONE_CAMERA)) == 0
    return out


def _edit_info(root: Path, edit: Callable[[dict[str, Any]], object]) -> None:
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    edit(info["features"])
    path.write_text(json.dumps(info))


def test_a_state_of_another_layout_is_refused_by_name(converted: Path) -> None:
    def joints(features: dict[str, Any]) -> None:
        features["observation.state"]["names"] = [f"{arm}_j{i}" for arm in ("left", "right")
                                                  for i in range(8)]

    _edit_info(converted, joints)
    with pytest.raises(DatasetError, match=r"'observation.state' has the names \['left_j0'.*"
                                           r"8 values per arm, \['left_x', 'left_y'"):
        ClipReader(converted)


def test_a_dataset_without_a_matching_action_is_refused_by_name(converted: Path) -> None:
    _edit_info(converted, lambda f: f.pop("action"))
    with pytest.raises(DatasetError, match=r"no feature 'action'; the clips read the commanded"):
        ClipReader(converted)


def test_a_bad_action_quaternion_names_the_action_rows(converted: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = next((converted / "data").glob("*/*.parquet"))
    table = pq.read_table(path)
    column = table.column("action").combine_chunks()
    action = column.flatten().to_numpy().reshape(len(column), -1).copy()
    action[2, 3:7] = 0.0  # frame 2's commanded left orientation: no rotation at all
    values = pa.FixedSizeListArray.from_arrays(pa.array(action.ravel(), pa.float32()), 16)
    pq.write_table(table.set_column(table.column_names.index("action"), "action", values), path)
    measured = ClipReader(converted, ClipConfig(frames=2, video_keys=(), plan_gripper="state"))
    assert np.isfinite(measured[1]["plan.poses"]).all()  # the state rows are fine
    commanded = ClipReader(converted, ClipConfig(frames=2, video_keys=()))
    with pytest.raises(DatasetError, match=r"episode 0, frames 1-3: action row of frame 2 \(left "
                                           r"arm\): orientation has norm 0"):
        commanded[1]
