"""`dreamx-phi train` on a LeRobot dataset converted from a synthetic bag (needs the converter)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dreamx_phi_ros.cli import main

reader = pytest.importorskip("dreamx_phi_ros.lerobot.reader")
synthetic = pytest.importorskip("dreamx_phi_ros.lerobot.synthetic")


def test_teacher_trains_on_a_converted_dataset(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    bag = synthetic.write_bag(tmp_path / "bag", synthetic.SyntheticBag(
        cameras=("top", "angle"), frames=14, depth=True, mask=True, textured=True))
    data = tmp_path / "data"
    assert main(["convert", str(bag), "--out", str(data)]) == 0
    from dreamx_phi_ros.train import LeRobotClips

    clips = LeRobotClips(data, frames=8, stride=1, cameras=["top", "angle"], size=(32, 32))
    assert len(clips) > 0
    clip = clips[0]
    assert clip.frames.shape == (9, 32, 32, 3)  # two views side by side, resized
    assert clip.mask is not None
    assert clip.depth is not None
    assert clip.poses is not None
    assert clip.poses.shape == (2, 9, 4, 4)
    # The plans' grippers are the commanded openings unless asked otherwise; the latent cache
    # tells the two apart.
    measured = LeRobotClips(data, frames=8, stride=1, cameras=["top", "angle"], size=(32, 32),
                            plan_gripper="state")
    raw = clips.reader[0]
    assert clip.grippers is not None
    assert measured[0].grippers is not None
    assert torch.allclose(torch.as_tensor(measured[0].grippers),
                          torch.as_tensor(raw["observation.state"][:, [7, 15]].T).double())
    assert clips.cache_key != measured.cache_key
    # The commanded poses come from the action rows and are told apart as well.
    commanded = LeRobotClips(data, frames=8, stride=1, cameras=["top", "angle"], size=(32, 32),
                             plan_poses="action")
    assert commanded[0].poses is not None
    assert commanded.cache_key != clips.cache_key
    # The key names the dataset: a copy elsewhere is another dataset to the cache.
    import shutil

    assert str(data.resolve()) in clips.cache_key
    copy = LeRobotClips(shutil.copytree(data, tmp_path / "copy"), frames=8, stride=1,
                        cameras=["top", "angle"], size=(32, 32))
    assert copy.cache_key != clips.cache_key
    out = tmp_path / "run"
    assert main(["train", "teacher", "--dataset", str(data), "--config", "tiny",
                 "--out", str(out), "--steps", "2", "--no-progress"]) == 0
    assert (out / "model" / "transformer.safetensors").exists()
    other = tmp_path / "run_state"
    assert main(["train", "teacher", "--dataset", str(data), "--config", "tiny",
                 "--out", str(other), "--steps", "1", "--no-progress", "--cameras", "top",
                 "--plan-gripper", "state", "--plan-poses", "action",
                 "--checkpoint-every", "1"]) == 0
    assert (other / "model" / "transformer.safetensors").exists()
    # Each model records how its clips were read, for the tools to read theirs alike; so does a
    # model exported from a checkpoint, and a run on clips that say nothing (synthetic ones)
    # keeps its init's record.
    from model.config import ModelConfig, TrainedOnConfig
    from model.export import export_training_checkpoint

    def record(folder: Path) -> TrainedOnConfig:
        return ModelConfig.load_json(folder / "config.json").trained_on

    period = 1.0 / clips.reader.fps  # stride 1: the dataset's own frame period
    assert record(out / "model") == TrainedOnConfig(cameras=("angle",), plan_poses="state",
                                                    plan_gripper="action", frame_period_s=period)
    wanted = TrainedOnConfig(cameras=("top",), plan_poses="action", plan_gripper="state",
                             frame_period_s=period)
    assert record(other / "model") == wanted
    assert record(export_training_checkpoint(other, tmp_path / "exported")) == wanted
    assert main(["train", "distill", "--dataset", "synthetic:2", "--config", "tiny",
                 "--init", str(other / "model"), "--out", str(tmp_path / "student"),
                 "--steps", "1", "--no-progress"]) == 0
    assert record(tmp_path / "student" / "model") == wanted


def test_train_subset_mixes_views_of_two_datasets(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    torch.set_num_threads(1)
    bag = synthetic.write_bag(tmp_path / "bag", synthetic.SyntheticBag(
        cameras=("top", "angle"), frames=14, depth=True, mask=True, textured=True))
    data = tmp_path / "data"
    assert main(["convert", str(bag), "--out", str(data)]) == 0
    from dreamx_phi_ros.train import LeRobotClips
    from dreamx_phi_ros.train_subset import EveryNthClip
    from model.config import ModelConfig

    per_view = len(EveryNthClip(LeRobotClips(data, frames=8, stride=1, cameras=["top"],
                                             size=(32, 32)), 2))
    out = tmp_path / "run"
    capsys.readouterr()
    assert main(["train-subset", "teacher", "--dataset", str(data), "--cameras", "top",
                 "--mix", str(data), "angle", "--clip-every", "2", "--config", "tiny",
                 "--out", str(out), "--steps", "1", "--no-progress"]) == 0
    assert f"{2 * per_view} of " in capsys.readouterr().out  # both views' clips
    record = ModelConfig.load_json(out / "model" / "config.json").trained_on
    assert record.cameras == ("top",)
    assert record.mixed_cameras == ("angle",)
    # A tool reading either view reads one the model was trained on: no warning.
    from dreamx_phi_ros.trained_on import camera_for

    assert camera_for(record, "angle", model="m") == "angle"
    assert "warning" not in capsys.readouterr().err
    camera_for(record, "front", model="m")
    assert "trained on ['top', 'angle']" in capsys.readouterr().err


def _layout(root: Path, info: dict[str, object], video: bytes) -> Path:
    """The files of a LeRobot dataset as far as its digest reads them."""
    import json

    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "episodes.jsonl").write_text('{"episode_index": 0, "length": 14}\n')
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000" / "episode_000000.parquet").write_bytes(b"rows")
    (root / "videos" / "chunk-000").mkdir(parents=True)
    (root / "videos" / "chunk-000" / "episode_000000.mp4").write_bytes(video)
    return root


def test_the_dataset_digest_tells_datasets_of_one_layout_apart(tmp_path: Path) -> None:
    from dreamx_phi_ros.train import dataset_digest

    info = {"codebase_version": "v2.1", "fps": 10, "total_frames": 14}
    digest = dataset_digest(_layout(tmp_path / "a", info, b"frames"))
    assert dataset_digest(_layout(tmp_path / "b", info, b"frames")) == digest  # same content
    # Other frames (a video of another size), other metadata: other digests.
    assert dataset_digest(_layout(tmp_path / "c", info, b"other frames")) != digest
    assert dataset_digest(_layout(tmp_path / "d", {**info, "total_frames": 15},
                                  b"frames")) != digest


def test_a_dataset_without_observation_state_is_named(tmp_path: Path) -> None:
    import json

    info = {"codebase_version": "v2.1", "fps": 10, "features": {
        "observation.images.top": {"dtype": "video", "shape": [32, 32, 3]}}}
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(reader.DatasetError, match=(
            r"meta/info\.json: no feature 'observation\.state'; the clips' plans are read "
            "from it")):
        reader.ClipReader(tmp_path)
    info["features"]["observation.state"] = {"dtype": "float32", "shape": [16]}
    (tmp_path / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(reader.DatasetError, match="a feature without names for 'observation.state'"):
        reader.ClipReader(tmp_path)
    del info["fps"]
    (tmp_path / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(reader.DatasetError, match=r"info\.json: no \['fps'\]"):
        reader.ClipReader(tmp_path)
