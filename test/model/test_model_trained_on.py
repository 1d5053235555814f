"""`ModelConfig.trained_on`: what a checkpoint records of its training clips, and how tools use it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dreamx_phi_ros.trained_on import (
    TrainedOnError,
    camera_for,
    camera_of,
    frame_period_for,
    frame_period_matches,
    plan_poses_for,
    read_trained_on,
    warn_frame_period,
)
from model.config import ModelConfig, TrainedOnConfig, preset
from model.errors import ModelConfigError


def test_the_record_validates_and_survives_the_json_round_trip(tmp_path: Path) -> None:
    record = TrainedOnConfig(cameras=("front_close",), plan_poses="action", plan_gripper="state")
    config = ModelConfig.from_dict({**preset("tiny").to_dict(),
                                    "trained_on": {"cameras": ["front_close"],
                                                   "plan_poses": "action",
                                                   "plan_gripper": "state"}})
    assert config.trained_on == record
    config.save_json(tmp_path / "config.json")
    assert ModelConfig.load_json(tmp_path / "config.json").trained_on == record
    for bad, field in (({"cameras": ("a", "a")}, "cameras"), ({"cameras": ("",)}, "cameras"),
                       ({"plan_poses": "measured"}, "plan_poses"),
                       ({"plan_gripper": "cmd"}, "plan_gripper"),
                       ({"frame_period_s": -0.1}, "frame_period_s"),
                       ({"frame_period_s": float("nan")}, "frame_period_s"),
                       ({"frame_period_s": True}, "frame_period_s"),
                       ({"frame_period_s": "0.1"}, "frame_period_s")):
        with pytest.raises(ModelConfigError, match=f"TrainedOnConfig.{field}"):
            TrainedOnConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(ModelConfigError, match="unknown key"):
        ModelConfig.from_dict({**preset("tiny").to_dict(), "trained_on": {"camera": "angle"}})


def test_a_config_from_before_the_record_loads_with_an_empty_one(tmp_path: Path) -> None:
    data = preset("tiny").to_dict()
    del data["trained_on"]
    (tmp_path / "config.json").write_text(json.dumps(data))
    assert read_trained_on(tmp_path) == TrainedOnConfig()
    assert camera_of(tmp_path, None) == "angle"  # the tools' earlier default
    assert read_trained_on(tmp_path / "missing") == TrainedOnConfig()
    (tmp_path / "config.json").write_text(json.dumps({**data, "trained_on": {"cameras": [""]}}))
    with pytest.raises(TrainedOnError, match="TrainedOnConfig.cameras"):
        read_trained_on(tmp_path)


def test_tools_default_to_the_recorded_camera_and_warn_on_another(
        capsys: pytest.CaptureFixture[str]) -> None:
    one = TrainedOnConfig(cameras=("front_close",), plan_poses="action")
    assert camera_for(one, None, model="m") == "front_close"
    assert camera_for(TrainedOnConfig(), None, model="m") == "angle"
    assert camera_for(TrainedOnConfig(), "top", model="m") == "top"
    assert capsys.readouterr().err == ""
    assert camera_for(one, "angle", model="m") == "angle"  # allowed: an experiment
    err = capsys.readouterr().err
    assert "--camera angle: m was trained on ['front_close']" in err
    with pytest.raises(TrainedOnError, match=r"views \['top', 'angle'\] side by side"):
        camera_for(TrainedOnConfig(cameras=("top", "angle")), None, model="m")
    assert plan_poses_for(one, None, model="m") == "action"
    assert plan_poses_for(TrainedOnConfig(), None, model="m") == "state"
    assert plan_poses_for(one, "state", model="m") == "state"
    assert "trained on plan poses read as 'action'" in capsys.readouterr().err
    with pytest.raises(TrainedOnError, match="--plan-poses x"):
        plan_poses_for(one, "x", model="m")


def test_the_shipped_model_records_what_it_was_trained_on() -> None:
    import dreamx_phi_ros

    shipped = Path(dreamx_phi_ros.__file__).resolve().parent / "default_model"
    assert read_trained_on(shipped) == TrainedOnConfig(cameras=("angle",), plan_poses="state",
                                                       plan_gripper="state", frame_period_s=0.1)


def test_inputs_of_another_frame_period_are_warned_about(capsys: pytest.CaptureFixture[str]) -> None:
    five = TrainedOnConfig(frame_period_s=0.2)
    assert frame_period_for(five) == 0.2
    assert frame_period_for(TrainedOnConfig()) == 0.1  # every model without the record is 10 fps
    assert frame_period_matches(five, 0.2 * 1.005)
    assert not frame_period_matches(five, 0.1)
    assert not warn_frame_period(five, 0.2, what="set s", model="m")
    assert capsys.readouterr().err == ""
    assert warn_frame_period(five, 0.1, what="set s", model="m")
    assert "set s has frames 0.1 s apart; m was trained on frames 0.2 s apart" in (
        capsys.readouterr().err)
    assert warn_frame_period(TrainedOnConfig(), 0.2, what="set s", model="m")
    assert "records none" in capsys.readouterr().err
