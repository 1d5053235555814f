"""Candidate sets: storage scheme, shared start state, and outcomes that differ as expected."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from dreamx_phi_ros.sim.candidates import CandidateConfig, CandidateResult, write_candidates
from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.messages import typestore
from msg_adapters.compressed import compressed_to_array
from msg_adapters.header import stamp_to_ns
from msg_adapters.pose import posearray_to_matrices

RENDER = RenderConfig(cameras=("angle",), height=32, width=48)
FRAMES = 81  # 8 s at 0.1 s, both ends


def make_set(path: Path, task: str, kinds: tuple[str, ...], seed: int = 11,
             **kwargs: float) -> list[CandidateResult]:
    return write_candidates(path, seed, SceneConfig(task=task), RENDER, RecordConfig(),
                            BagConfig(), CandidateConfig(kinds=kinds, **kwargs))


@pytest.fixture(scope="module")
def transfer_set(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[CandidateResult]]:
    path = tmp_path_factory.mktemp("cands") / "transfer"
    return path, make_set(path, "transfer_cube", ("nominal", "wrong_arm", "no_receive"))


def test_wrong_arm_fails_where_nominal_succeeds(
        transfer_set: tuple[Path, list[CandidateResult]]) -> None:
    _, results = transfer_set
    outcome = {r.kind: r.outcome for r in results}
    assert outcome["nominal"].success
    assert not outcome["wrong_arm"].success
    assert not outcome["no_receive"].success
    # The cube ends up held high by the left arm only in the nominal plan.
    assert outcome["nominal"].object_pos[2] > 0.1
    assert outcome["no_receive"].object_pos[2] < 0.05


def test_insertion_wrong_arm_fails(tmp_path: Path) -> None:
    results = make_set(tmp_path / "ins", "insertion", ("nominal", "wrong_arm"), seed=12)
    assert [r.outcome.success for r in results] == [True, False]


def test_storage_scheme(transfer_set: tuple[Path, list[CandidateResult]]) -> None:
    path, results = transfer_set
    store = typestore()
    topics: dict[str, list[tuple[int, object]]] = {}
    with Reader(path) as reader:
        for conn, t, raw in reader.messages():
            topics.setdefault(conn.topic, []).append((t, store.deserialize_cdr(raw, conn.msgtype)))
    (index_msg,) = topics["/candidates/index"]
    index = json.loads(index_msg[1].data)  # type: ignore[attr-defined]
    assert index["frames"] == FRAMES
    assert index["period_ns"] == 100_000_000
    assert [c["kind"] for c in index["candidates"]] == ["nominal", "wrong_arm", "no_receive"]
    assert len(topics["/observation/angle/image/compressed"]) == 1  # the start observation
    first_frames = []
    for i, result in enumerate(results):
        prefix = f"/candidates/c{i:02d}"
        outcome = json.loads(topics[f"{prefix}/outcome"][0][1].data)  # type: ignore[attr-defined]
        assert outcome == index["candidates"][i]
        assert outcome["success"] == result.outcome.success
        plan = posearray_to_matrices(topics[f"{prefix}/plan/left"][0][1])
        assert plan.shape == (FRAMES, 4, 4)
        assert np.allclose(plan, result.poses[0])
        frames = topics[f"{prefix}/angle/image/compressed"]
        assert len(frames) == FRAMES
        stamps = [stamp_to_ns(m.header.stamp) for _, m in frames]  # type: ignore[attr-defined]
        assert stamps == [k * 100_000_000 for k in range(FRAMES)]
        first_frames.append(compressed_to_array(frames[0][1]))
        final = topics[f"{prefix}/object_pose"][0][1]
        assert final.pose.position.z == pytest.approx(result.outcome.object_pos[2])  # type: ignore[attr-defined]
    # Every candidate starts from the same state: identical first frames.
    assert all(np.array_equal(first_frames[0], f) for f in first_frames[1:])


def test_later_start_blends_without_a_jump(tmp_path: Path) -> None:
    results = make_set(tmp_path / "late", "transfer_cube", ("nominal", "grasp_offset"),
                       start_time=1.0)
    assert results[0].outcome.success
    # Both plans start at the same commanded pose (the blend starts from the nominal plan).
    assert np.allclose(results[0].poses[:, 0], results[1].poses[:, 0])
    assert results[0].poses.shape[1] == 71


def test_bad_start_time(tmp_path: Path) -> None:
    with pytest.raises(SimError, match="is not before the episode end"):
        make_set(tmp_path / "x", "transfer_cube", ("nominal",), start_time=9.0)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(("start_time", "message"), [
    (1.45, "not a multiple of control_period"),
    (1.42, "not a multiple of plan_period"),
])
def test_start_time_off_the_frame_grid_is_refused(tmp_path: Path, start_time: float,
                                                   message: str) -> None:
    # Silently rounded, or a future whose last frame is not the end where success is decided.
    with pytest.raises(SimError, match=message):
        make_set(tmp_path / "x", "transfer_cube", ("nominal",), start_time=start_time)
    assert not (tmp_path / "x").exists()
