"""Training-data recorder: seed ranges, plan-kind mix, perturbed plans, resumable recording."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.dataset import (
    HELD_OUT_SEEDS,
    PLAN_KINDS,
    SAFE_BOX,
    TRAIN_SEEDS,
    DatasetConfig,
    make_plan,
    planned_episodes,
    record_dataset,
)
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.policies import scripted_plan
from dreamx_phi_ros.sim.scene import load_scene
from dreamx_phi_ros.sim.world import World


def test_train_and_held_out_seeds_never_mix() -> None:
    assert set(TRAIN_SEEDS).isdisjoint(HELD_OUT_SEEDS)
    with pytest.raises(SimError, match="HELD_OUT_SEEDS"):
        DatasetConfig(first_seed=TRAIN_SEEDS.start, episodes=2, held_out=True)
    with pytest.raises(SimError, match="TRAIN_SEEDS"):
        DatasetConfig(first_seed=HELD_OUT_SEEDS.start - 1, episodes=2)
    with pytest.raises(SimError, match="weights has kind 'teleport'"):
        DatasetConfig(weights=(("teleport", 1.0),))


def test_plan_kind_mix_is_deterministic_and_varied() -> None:
    config = DatasetConfig(episodes=400)
    kinds = [config.kind_for("transfer_cube", s) for s in range(10_000, 10_400)]
    assert kinds == [config.kind_for("transfer_cube", s) for s in range(10_000, 10_400)]
    counts = Counter(kinds)
    assert set(counts) == set(PLAN_KINDS)
    assert 0.15 < counts["scripted"] / 400 < 0.35  # a quarter scripted, the rest perturbed
    assert "no_receive" not in {config.kind_for("insertion", s) for s in range(10_000, 10_400)}


@pytest.fixture(scope="module")
def world() -> World:
    scene = SceneConfig(task="transfer_cube")
    w = World(load_scene(scene, 10_007), scene)
    w.reset(10_007)
    return w


@pytest.mark.parametrize("kind", [k for k in PLAN_KINDS if k != "scripted"])
def test_every_perturbed_plan_differs_from_the_scripted_plan(world: World, kind: str) -> None:
    config = DatasetConfig()
    ref, _ = scripted_plan(world).sample(0.0, 0.1, 81)
    poses, grippers = make_plan(world, kind, 10_007, config)[0].sample(0.0, 0.1, 81)
    ref_g = scripted_plan(world).sample(0.0, 0.1, 81)[1]
    assert np.abs(poses - ref).max() > 0.01 or np.abs(grippers - ref_g).max() > 0.1
    again, _ = make_plan(world, kind, 10_007, config)[0].sample(0.0, 0.1, 81)
    np.testing.assert_array_equal(poses, again)


def test_idle_arm_holds_its_start_pose(world: World) -> None:
    poses, grippers = make_plan(world, "idle_left", 10_007, DatasetConfig())[0].sample(0.0, 0.1, 81)
    assert np.abs(poses[0] - poses[0, :1]).max() < 1e-12
    assert np.all(grippers[0] == 0.0)
    assert np.abs(poses[1] - poses[1, :1]).max() > 0.05  # the other arm still works


def test_random_motion_stays_in_the_safe_box(world: World) -> None:
    for seed in range(10_000, 10_020):
        poses, _ = make_plan(world, "random_motion", seed, DatasetConfig())[0].sample(0.0, 0.1, 81)
        for a, arm in enumerate(("left", "right")):
            (x0, x1), (y0, y1), (z0, _z1) = SAFE_BOX[arm]
            later = poses[a, 9:, :3, 3]  # after the first waypoint (>= 0.8 s) inside the box
            assert later[:, 2].min() >= min(z0, poses[a, 0, 2, 3]) - 1e-9
            assert later[:, 0].min() >= min(x0, poses[a, 0, 0, 3]) - 1e-9
            assert later[:, 0].max() <= max(x1, poses[a, 0, 0, 3]) + 1e-9
            assert later[:, 1].min() >= y0 - 1e-9
            assert later[:, 1].max() <= y1 + 1e-9


def test_record_dataset_writes_bags_and_resumes(tmp_path: Path) -> None:
    config = DatasetConfig(tasks=("transfer_cube",), variants=("clean",), episodes=2,
                           episode_duration=0.4)
    render = RenderConfig(cameras=("angle",), height=48, width=64)
    record = RecordConfig(record_every=5)
    first = record_dataset(tmp_path, config, render, record, BagConfig(), show_progress=False)
    assert [d.success is not None for d in first] == [True, True]
    names = sorted(p.name for p in tmp_path.iterdir() if p.is_dir())
    assert names == sorted(d.path.name for d in first)
    meta = (first[0].path / "metadata.yaml").read_text()
    assert "dreamx.plan_kind" in meta
    assert first[0].kind in meta
    again = record_dataset(tmp_path, config, render, record, BagConfig(), show_progress=False)
    assert [d.success for d in again] == [None, None]  # skipped: already there
    manifest = json.loads((tmp_path / "dataset.json").read_text())
    assert len(manifest["runs"]) == 2
    with pytest.raises(SimError, match="other settings"):
        record_dataset(tmp_path, config, RenderConfig(cameras=("top",), height=48, width=64),
                       record, BagConfig(), show_progress=False)
    # The same bag names with another waypoint noise would be other episodes: refused, by name.
    noisier = dataclasses.replace(config, waypoint_noise_m=0.08)
    with pytest.raises(SimError, match=r"seed10000_\w+ exists, recorded with other episode "
                                       r"settings .*\"waypoint_noise_m\": 0.04"):
        record_dataset(tmp_path, noisier, render, record, BagConfig(), show_progress=False)


def test_switched_plan_follows_the_scripted_plan_until_its_switch_time(world: World) -> None:
    config = DatasetConfig(switch_time=(1.0, 2.0))
    plan, params = make_plan(world, "wrong_arm", 10_007, config)
    t0 = params["switch_time"]
    assert 1.0 <= t0 <= 2.0
    assert make_plan(world, "wrong_arm", 10_007, config)[1] == params  # deterministic
    ref = scripted_plan(world)
    from_zero, _ = make_plan(world, "wrong_arm", 10_007, DatasetConfig())
    before = np.arange(0.0, t0, 0.1)
    after = np.arange(t0 + config.switch_blend + 1e-6, 8.0, 0.1)
    for arm in ("left", "right"):
        for t in before:
            np.testing.assert_allclose(plan.at(arm, t)[0], ref.at(arm, t)[0])
        for t in after:
            np.testing.assert_allclose(plan.at(arm, t)[0], from_zero.at(arm, t)[0])
    # The switch really changes the plan after it (the arms swap their trajectories).
    assert max(np.abs(plan.at("left", t)[0] - ref.at("left", t)[0]).max() for t in after) > 0.05
    # The scripted plan has nothing to switch to; the perturbation's magnitudes do not move.
    assert "switch_time" not in make_plan(world, "scripted", 10_007, config)[1]
    offset = make_plan(world, "grasp_offset", 10_007, config)[1]
    assert offset["grasp_offset"] == make_plan(world, "grasp_offset", 10_007,
                                               DatasetConfig())[1]["grasp_offset"]


def test_switch_time_is_validated() -> None:
    with pytest.raises(SimError, match="switch_time"):
        DatasetConfig(switch_time=(3.0, 1.0))
    with pytest.raises(SimError, match="switch_time"):
        DatasetConfig(switch_time=(1.0, 8.0), episode_duration=8.0)
    with pytest.raises(SimError, match="switch_blend"):
        DatasetConfig(switch_blend=0.0)


def test_switched_episodes_are_named_and_record_their_switch(tmp_path: Path) -> None:
    config = DatasetConfig(tasks=("transfer_cube",), variants=("clean",), episodes=1,
                           episode_duration=0.6, weights=(("wrong_arm", 1.0),),
                           switch_time=(0.2, 0.3))
    render = RenderConfig(cameras=("angle",), height=48, width=64)
    [done] = record_dataset(tmp_path, config, render, RecordConfig(), BagConfig(),
                            show_progress=False)
    assert done.path.name == "transfer_cube_clean_seed10000_wrong_arm_switched"
    assert "switch_time" in (done.path / "metadata.yaml").read_text()


def test_weights_option_parses_kind_weight_pairs() -> None:
    from dreamx_phi_ros.sim.dataset_cli import parse_weights

    assert parse_weights(["wrong_arm=2", "high_meet=0.5"]) == (("wrong_arm", 2.0),
                                                               ("high_meet", 0.5))
    for bad in ("wrong_arm", "=2", "wrong_arm=lots", "wrong_arm=inf"):
        with pytest.raises(SimError, match="KIND=WEIGHT"):
            parse_weights([bad])


def test_dataset_command_rejects_bad_mix_options(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    out = tmp_path / "bags"
    assert main(["dataset", "--out", str(out), "--only-scripted", "--weights", "wrong_arm=1"]) == 2
    assert "--only-scripted and --weights" in capsys.readouterr().err
    assert main(["dataset", "--out", str(out), "--weights", "teleport=1"]) == 2
    assert "teleport" in capsys.readouterr().err
    assert main(["dataset", "--out", str(out), "--switch-time", "5", "1"]) == 2
    assert "switch_time" in capsys.readouterr().err
    assert not out.exists()  # nothing recorded


def test_manifest_update_waits_for_the_folder_lock(tmp_path: Path) -> None:
    import fcntl
    import threading

    config = DatasetConfig(tasks=("transfer_cube",), variants=("clean",), episodes=1,
                           episode_duration=0.2)
    render = RenderConfig(cameras=("angle",), height=48, width=64)
    tmp_path.mkdir(exist_ok=True)
    with open(tmp_path / ".dataset.json.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another recorder is updating the manifest
        worker = threading.Thread(target=record_dataset, args=(
            tmp_path, config, render, RecordConfig(), BagConfig()), kwargs={"show_progress": False})
        worker.start()
        worker.join(timeout=1.0)
        assert worker.is_alive()
        assert not (tmp_path / "dataset.json").exists()
    worker.join(timeout=60)
    assert not worker.is_alive()
    assert len(json.loads((tmp_path / "dataset.json").read_text())["runs"]) == 1


def test_every_kind_records_each_seed_under_every_weighted_kind() -> None:
    weights = (("scripted", 1.0), ("early_close", 1.0), ("no_receive", 2.0), ("wrong_arm", 0.0))
    config = DatasetConfig(episodes=2, weights=weights, every_kind=True)
    planned = list(planned_episodes(config))
    transfer = [(s, k) for t, v, s, k in planned if t == "transfer_cube" and v == "clean"]
    insertion = [(s, k) for t, v, s, k in planned if t == "insertion" and v == "clean"]
    assert transfer == [(10_000, "scripted"), (10_000, "early_close"), (10_000, "no_receive"),
                        (10_001, "scripted"), (10_001, "early_close"), (10_001, "no_receive")]
    assert insertion == [(10_000, "scripted"), (10_000, "early_close"),
                         (10_001, "scripted"), (10_001, "early_close")]  # no_receive: transfer only
    drawn = list(planned_episodes(DatasetConfig(episodes=2, weights=weights)))
    assert len(drawn) == 2 * len(config.tasks) * len(config.variants)
