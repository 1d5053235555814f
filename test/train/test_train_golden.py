"""A checked-in loss curve of the tiny teacher run, compared on every test run.

A change to the objectives, the data order, the seeding or the tiny model shows up here. When
the change is intended, regenerate the curve with ``DREAMX_UPDATE_GOLDEN=1 pytest
test/train/test_train_golden.py`` and commit the JSON with the change that caused it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from model.data import SyntheticClips
from model.trainer import recipe, train

GOLDEN = Path(__file__).with_name("golden_tiny_teacher_losses.json")


def test_tiny_teacher_loss_curve_matches_the_golden_one(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    result = train(recipe("teacher", "tiny", steps=20, held_out_episodes=0),
                   SyntheticClips(2, frames=9, height=32, width=32), tmp_path,
                   show_progress=False, log=lambda _: None)
    if os.environ.get("DREAMX_UPDATE_GOLDEN") == "1":
        GOLDEN.write_text(json.dumps([round(x, 6) for x in result.losses]) + "\n")
    golden = json.loads(GOLDEN.read_text())
    assert result.losses == pytest.approx(golden, rel=1e-3)
