"""Config validation: every bad value is named with what was expected."""

from __future__ import annotations

import pytest

from dreamx_phi_ros.sim.candidates import CandidateConfig
from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.policies import PlanParams


@pytest.mark.parametrize(("build", "match"), [
    (lambda: SceneConfig(task="stack"), r"task='stack' is not valid; expected one of"),
    (lambda: SceneConfig(variant="dark"), r"variant='dark'"),
    (lambda: SceneConfig(control_period=0.0), r"control_period=0.0 .* > 0"),
    (lambda: SceneConfig(episode_duration=0.01), r"episode_duration=0.01 is shorter"),
    (lambda: RenderConfig(cameras=()), r"cameras=\(\) is not valid"),
    (lambda: RenderConfig(cameras=("nose",)), r"cameras='nose'"),
    (lambda: RenderConfig(cameras=("top", "top")), r"duplicates"),
    (lambda: RenderConfig(height=8), r"height=8 .* \[16, 2048\]"),
    (lambda: RecordConfig(record_every=0), r"record_every=0"),
    (lambda: RecordConfig(plan_period=-1.0), r"plan_period=-1.0"),
    (lambda: RecordConfig(plan_horizon=0), r"plan_horizon=0"),
    (lambda: BagConfig(storage="rosbag1"), r"storage='rosbag1'"),
    (lambda: BagConfig(image_transport="theora"), r"image_transport='theora'"),
    (lambda: BagConfig(jpeg_quality=0), r"jpeg_quality=0"),
    (lambda: CandidateConfig(kinds=("teleport",)), r"kinds has 'teleport'"),
    (lambda: CandidateConfig(start_time=-1.0), r"start_time=-1.0"),
    (lambda: PlanParams(close_shift=5.0), r"close_shift=5.0"),
])
def test_bad_config_is_named(build: object, match: str) -> None:
    with pytest.raises(SimError, match=match):
        build()  # type: ignore[operator]


def test_steps_and_instruction() -> None:
    scene = SceneConfig(task="insertion")
    assert scene.steps == 400
    assert "peg" in scene.instruction


def test_no_receive_only_for_transfer_cube() -> None:
    with pytest.raises(SimError, match="only applies to task 'transfer_cube'"):
        CandidateConfig(kinds=("no_receive",)).kinds_for("insertion")
