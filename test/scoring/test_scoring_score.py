"""`dreamx-phi score`: a synthetic bag replayed through the model double into a report folder."""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from predictor_doubles import EncodingPredictor
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from dreamx_phi_ros.cli import main
from dreamx_phi_ros.scoring import metrics
from dreamx_phi_ros.scoring.replay import ReplayError
from dreamx_phi_ros.scoring.score import ScoreConfig, ScoreError, score_bag
from msg_adapters.header import make_header
from msg_adapters.image import array_to_image
from msg_adapters.joints import arrays_to_jointtrajectory
from msg_adapters.pose import matrices_to_posearray

STORE = get_typestore(Stores.ROS2_JAZZY)
PERIOD_NS = 100_000_000
T0 = 1_000_000_000


def _poses(xs: list[float]) -> np.ndarray:
    m = np.tile(np.eye(4), (len(xs), 1, 1))
    m[:, 0, 3] = xs
    return m


def write_bag(path: Path, *, frames: int = 12, plans: bool = True, candidates: bool = True,
              camera: str = "angle", sim_layout: bool = False, retype: str = "",
              repeat: str = "") -> None:
    """Camera frames whose red channel is their index; a plan (and a candidate) every 4 frames.
    The topic ``retype`` carries std_msgs/msg/Int32 instead; ``repeat``'s first message is
    written twice."""
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns: dict[str, object] = {}

    def put(topic: str, kind: str, stamp: int, msg: object) -> None:
        if topic == retype:
            kind, msg = "std_msgs/msg/Int32", STORE.types["std_msgs/msg/Int32"](data=7)
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, kind, typestore=STORE)
        for _ in range(2 if topic == repeat and stamp == T0 else 1):
            writer.write(conns[topic], stamp, STORE.serialize_cdr(msg, kind))

    put("/instruction", "std_msgs/msg/String", T0, STORE.types["std_msgs/msg/String"](data="go"))
    for i in range(frames):
        stamp = T0 + i * PERIOD_NS
        image = np.zeros((24, 32, 3), np.uint8)
        image[..., 0] = i * 10
        put(f"/observation/{camera}/image", "sensor_msgs/msg/Image", stamp, array_to_image(
            image, "rgb8", header=make_header(stamp, f"{camera}_optical", "rosbags"),
            flavour="rosbags"))
        if plans and i % 4 == 0:
            groups = {"/": 0.02, "/candidates/1/": 0.05} if candidates else {"/": 0.02}
            if sim_layout and i == 0:
                groups = {"/candidates/c00/": 0.02}
            for prefix, step in groups.items():
                header = make_header(stamp, "world", "rosbags")
                for arm, xs in (("left", [step * k for k in range(5)]), ("right", [0.0] * 5)):
                    put(f"{prefix}plan/{arm}", "geometry_msgs/msg/PoseArray", stamp,
                        matrices_to_posearray(_poses(xs), header=header, flavour="rosbags"))
                put(f"{prefix}plan/gripper", "trajectory_msgs/msg/JointTrajectory", stamp,
                    arrays_to_jointtrajectory(["left", "right"], np.full((5, 2), 0.5),
                                              np.arange(5) * 0.1, stamp_ns=stamp,
                                              frame_id="world", flavour="rosbags"))
    if sim_layout:  # the simulator's candidate set: the candidate's own rollout and an index
        for k in range(5):
            stamp = T0 + k * PERIOD_NS
            image = np.full((24, 32, 3), 200, np.uint8)
            put(f"/candidates/c00/{camera}/image", "sensor_msgs/msg/Image", stamp, array_to_image(
                image, "rgb8", header=make_header(stamp, f"{camera}_optical", "rosbags"),
                flavour="rosbags"))
        index = {"candidates": [{"id": "c00", "kind": "nominal", "success": True}]}
        put("/candidates/index", "std_msgs/msg/String", T0,
            STORE.types["std_msgs/msg/String"](data=json.dumps(index)))
    writer.close()


class FutureAwarePredictor(EncodingPredictor):
    """A double whose frames resemble the recorded future only for the recorded plan's motion."""

    def _rollout(self, frame: np.ndarray, poses: np.ndarray) -> np.ndarray:
        out = super()._rollout(frame, poses)
        start = int(frame[0, 0, 0])
        recorded_like = abs(poses[0, 1, 0, 3] - 0.02) < 1e-6
        for k in range(out.shape[0]):
            out[k] = 255
            if recorded_like:
                out[k] = 0
                out[k, ..., 0] = start + k * 10
        return out


def test_score_writes_a_ranked_report(tmp_path: Path) -> None:
    bag = tmp_path / "demo"
    write_bag(bag)
    out = tmp_path / "report"
    goal = tmp_path / "goal.png"
    cv2.imwrite(str(goal), np.full((24, 32, 3), 255, np.uint8))
    predictor = FutureAwarePredictor(image_size=(12, 16), max_frames=5)
    results = score_bag(ScoreConfig(bag=bag, out=out, limit=0), predictor)
    assert [o["stamp_ns"] for o in results["observations"]] == [T0, T0 + 4 * PERIOD_NS,
                                                                T0 + 8 * PERIOD_NS]
    first = results["observations"][0]
    assert first["instruction"] == "go"
    names = [c["name"] for c in first["candidates"]]
    assert names == ["recorded", "candidates_1"]  # the recorded plan predicts the future best
    recorded, other = first["candidates"]
    assert recorded["rank"] == 1
    assert recorded["recorded_frames"] == 4
    assert recorded["psnr_db"] == pytest.approx(100.0)
    assert other["psnr_db"] < 20
    # The last observation's future runs past the end of the bag: only 3 recorded frames.
    assert results["observations"][2]["candidates"][0]["recorded_frames"] == 3
    assert predictor.calls == [("predict_many", 2)] * 3
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["observations"] == results["observations"]
    html = (out / "index.html").read_text()
    assert "candidates_1" in html
    assert "PSNR" in html
    assert "<i>own rollout</i> is the future the simulator rendered" in html  # the column's values
    for item in results["observations"]:
        for c in item["candidates"]:
            sheet = cv2.imread(str(out / c["sheet"]))
            assert sheet.shape == (2 * 12 * 2, 5 * 16 * 2, 3)  # predicted over recorded, x2
            assert (out / c["video"]).stat().st_size > 0
    mcap = list((out / "predictions").glob("*.mcap"))
    assert len(mcap) == 1
    from rosbags.highlevel import AnyReader

    with AnyReader([out / "predictions"], default_typestore=STORE) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts == {f"/prediction/t{i:03d}/{name}/image": 5 for i in range(3)
                      for name in ("recorded", "candidates_1")}  # 3 observation times x 5 frames
    # A goal ranks by final-frame distance instead: the all-white candidate wins.
    ranked = score_bag(ScoreConfig(bag=bag, out=tmp_path / "goal-report", limit=1, goal=goal),
                       predictor)
    assert [c["name"] for c in ranked["observations"][0]["candidates"]] == [
        "candidates_1", "recorded"]
    assert ranked["observations"][0]["candidates"][0]["goal_distance"] == pytest.approx(0.0)


def test_score_reads_extra_candidates_from_a_file(tmp_path: Path) -> None:
    bag = tmp_path / "demo"
    write_bag(bag, candidates=False)
    file = tmp_path / "cands.npz"
    poses = np.tile(np.eye(4), (3, 2, 4, 1, 1))
    poses[:, 0, :, 0, 3] = np.array([0.1, 0.2, 0.3])[:, None]
    np.savez(file, poses=poses, grippers=np.zeros((3, 2, 4)),
             names=np.array(["a", "b", "c"]))
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", at_s=(0.35,),
                                    candidates_file=file), predictor)
    (item,) = results["observations"]
    assert item["stamp_ns"] == T0 + 4 * PERIOD_NS
    assert sorted(c["name"] for c in item["candidates"]) == ["a", "b", "c", "recorded"]
    assert sorted(predictor.calls) == [("predict_many", 1), ("predict_many", 3)]


def test_bag_without_needed_topics_is_a_clear_error(tmp_path: Path) -> None:
    bag = tmp_path / "noplans"
    write_bag(bag, plans=False)
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    with pytest.raises(ReplayError, match=r"lacks /plan/\{gripper,left,right\}"):
        score_bag(ScoreConfig(bag=bag, out=tmp_path / "r"), predictor)
    with pytest.raises(ReplayError, match=r"lacks /observation/top/image .*cameras \['angle'\]"):
        score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", camera="top"), predictor)
    assert not (tmp_path / "r").exists()


def test_missing_topics_name_their_own_remedy(tmp_path: Path) -> None:
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    write_bag(tmp_path / "noplans", plans=False)
    with pytest.raises(ReplayError) as info:
        score_bag(ScoreConfig(bag=tmp_path / "noplans", out=tmp_path / "r"), predictor)
    assert "To score it, record the plans too" in str(info.value)
    assert "--camera" not in str(info.value)
    write_bag(tmp_path / "plans", camera="angle")
    with pytest.raises(ReplayError) as info:
        score_bag(ScoreConfig(bag=tmp_path / "plans", out=tmp_path / "r", camera="top"), predictor)
    assert str(info.value).endswith("To score it, choose --camera among ['angle']")


def test_a_folder_of_bags_or_a_one_frame_horizon_is_a_clear_error(tmp_path: Path) -> None:
    write_bag(tmp_path / "bags" / "one")
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    with pytest.raises(ReplayError, match=r"bags is a folder of 1 bag\(s\) \(one\), not a bag: "
                                          r"score one bag, e.g. .*bags/one"):
        score_bag(ScoreConfig(bag=tmp_path / "bags", out=tmp_path / "r"), predictor)
    with pytest.raises(ScoreError, match="--horizon 1: expected at least 2 frames"):
        ScoreConfig(bag=tmp_path / "bags" / "one", out=tmp_path / "r", horizon=1)


def test_existing_report_and_missing_checkpoint_are_refused(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    (tmp_path / "r").mkdir()
    with pytest.raises(ScoreError, match="exists already"):
        ScoreConfig(bag=tmp_path, out=tmp_path / "r")
    code = main(["score", str(tmp_path / "nobag"), "--checkpoint", str(tmp_path / "none"),
                 "--out", str(tmp_path / "new")])
    assert code == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_score_without_a_checkpoint_uses_the_shipped_model(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    torch = pytest.importorskip("torch")
    from dreamx_phi_ros import shipped

    bag = tmp_path / "bag"
    write_bag(bag)
    torch.set_num_threads(2)
    assert main(["score", str(bag), "--out", str(tmp_path / "r"), "--limit", "1"]) == 0
    assert torch.get_num_threads() == 1  # --threads' default
    results = json.loads((tmp_path / "r" / "results.json").read_text())
    assert results["model"] == "sim-small"
    assert results["image_size"] == [96, 128]
    monkeypatch.setattr(shipped, "DEFAULT_MODEL", tmp_path / "none")
    capsys.readouterr()
    assert main(["score", str(bag), "--out", str(tmp_path / "r2")]) == 2
    assert "no default model is shipped" in capsys.readouterr().err
    assert not (tmp_path / "r2").exists()
    assert main(["score", str(bag), "--out", str(tmp_path / "r3"), "--threads", "-1"]) == 2
    assert "--threads -1: expected 0 (PyTorch's default) or more" in capsys.readouterr().err


def test_ssim_is_wang_et_al_over_the_windows_inside_the_frame() -> None:
    import cv2

    rng = np.random.default_rng(3)
    b = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    a = np.clip(b + rng.normal(0, 25, b.shape), 0, 255).astype(np.uint8)
    a[:6] = b[:6] // 2  # a difference along the border, which padding would soften
    x, y = (cv2.cvtColor(f, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0 for f in (a, b))
    g = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()

    def filt(v: np.ndarray) -> np.ndarray:  # the 'valid' windows of Wang et al.'s code
        return np.einsum("ijkl,kl->ij", np.lib.stride_tricks.sliding_window_view(v, (11, 11)), w)

    mx, my = filt(x), filt(y)
    vx, vy, cxy = filt(x * x) - mx**2, filt(y * y) - my**2, filt(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    expected = (((2 * mx * my + c1) * (2 * cxy + c2))
                / ((mx**2 + my**2 + c1) * (vx + vy + c2))).mean()
    assert metrics.ssim(a, b) == pytest.approx(expected, rel=1e-9)
    with pytest.raises(metrics.MetricError, match="11x11"):
        metrics.ssim(a[:10], b[:10])


def test_metrics_behave() -> None:
    a = np.zeros((16, 16, 3), np.uint8)
    b = a.copy()
    b[:8] = 255
    assert metrics.psnr(a, a) == 100.0
    assert metrics.psnr(a, b) == pytest.approx(10 * np.log10(2), abs=1e-9)
    assert metrics.ssim(a, a) == pytest.approx(1.0)
    assert metrics.ssim(a, b) < 0.9
    assert metrics.goal_distance(a, b) == pytest.approx(np.sqrt(0.5))
    with pytest.raises(metrics.MetricError, match="shapes"):
        metrics.psnr(a, b[:8])


def test_score_command_end_to_end_on_the_tiny_model(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    checkpoint = tmp_path / "tiny"
    save_checkpoint(checkpoint, build_model(preset("tiny"), seed=0))
    bag = tmp_path / "demo"
    write_bag(bag)
    out = tmp_path / "report"
    code = main(["score", str(bag), "--checkpoint", str(checkpoint), "--out", str(out),
                 "--limit", "1"])
    assert code == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("scored 2 candidates at 1 observation time (best: ")
    assert last.endswith(f"report: {out / 'index.html'}")
    results = json.loads((out / "results.json").read_text())
    assert results["model"] == "tiny"
    assert [c["frames"] for c in results["observations"][0]["candidates"]] == [5, 5]
    assert all(c["psnr_db"] is not None for c in results["observations"][0]["candidates"])


def test_score_reads_the_camera_the_model_was_trained_on(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    import dataclasses

    from model.checkpoint import build_model, save_checkpoint
    from model.config import TrainedOnConfig, preset

    parts = build_model(preset("tiny"), seed=0)
    parts.config = dataclasses.replace(parts.config,
                                       trained_on=TrainedOnConfig(cameras=("front_close",)))
    save_checkpoint(tmp_path / "tiny", parts)
    bag = tmp_path / "bag"
    write_bag(bag, camera="front_close")
    assert main(["score", str(bag), "--checkpoint", str(tmp_path / "tiny"), "--out",
                 str(tmp_path / "r"), "--limit", "1"]) == 0
    assert json.loads((tmp_path / "r" / "results.json").read_text())["camera"] == "front_close"
    assert "warning" not in capsys.readouterr().err
    # Another camera is the user's to choose, and is warned about.
    assert main(["score", str(bag), "--checkpoint", str(tmp_path / "tiny"), "--out",
                 str(tmp_path / "r2"), "--limit", "1", "--camera", "angle"]) == 2
    err = capsys.readouterr().err
    assert "--camera angle:" in err
    assert "trained on ['front_close']" in err
    assert "lacks /observation/angle/image" in err
    # Plans 0.1 s apart for a model trained on frames 0.2 s apart are scored, and named.
    parts.config = dataclasses.replace(parts.config, trained_on=TrainedOnConfig(
        cameras=("front_close",), frame_period_s=0.2))
    save_checkpoint(tmp_path / "tiny5", parts)
    assert main(["score", str(bag), "--checkpoint", str(tmp_path / "tiny5"), "--out",
                 str(tmp_path / "r3"), "--limit", "1"]) == 0
    assert f"a plan in {bag} has frames 0.1 s apart; tiny was trained on frames 0.2 s" in (
        capsys.readouterr().err)


def test_simulator_candidate_sets_are_scored_against_their_own_rollout(tmp_path: Path) -> None:
    bag = tmp_path / "cands"
    write_bag(bag, frames=1, sim_layout=True)
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r"), predictor)
    (item,) = results["observations"]
    (candidate,) = item["candidates"]
    assert candidate["name"] == "candidates_c00"
    assert (candidate["kind"], candidate["success"]) == ("nominal", True)
    assert candidate["future_source"] == "own rollout"
    assert candidate["recorded_frames"] == 4
    assert "nominal" in (tmp_path / "r" / "index.html").read_text()


@pytest.mark.slow
def test_score_a_simulated_candidate_set(tmp_path: Path) -> None:
    """The simulator's candidate bag (8 candidates, own rollouts, index) scored end to end."""
    pytest.importorskip("mujoco")
    assert main(["sim", "candidates", "--out", str(tmp_path / "sim"), "--cameras", "angle",
                 "--height", "96", "--width", "128", "--start-time", "1.0"]) == 0
    (bag,) = (tmp_path / "sim").iterdir()
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=9)
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r"), predictor)
    (item,) = results["observations"]
    own = [c for c in item["candidates"] if c["future_source"] == "own rollout"]
    assert len(own) == 8
    assert {c["kind"] for c in own} >= {"nominal"}
    assert all(c["recorded_frames"] == 8 for c in own)
    assert any(c["success"] for c in own)


REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["transfer_cube_clean_seed0000",
                                  "transfer_cube_clean_seed0002_candidates"])
def test_shipped_sample_bags_score(tmp_path: Path, name: str) -> None:
    bag = REPO / "bags" / name
    if not bag.is_dir():
        pytest.skip(f"sample bag {name} not in this tree")
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=9)
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", limit=2), predictor)
    assert results["observations"]
    assert results["refused_plans"] == []
    for item in results["observations"]:
        assert item["instruction"]
        assert all(c["frames"] == 9 for c in item["candidates"])
    if name.endswith("candidates"):
        (item,) = results["observations"]
        own = [c for c in item["candidates"] if c["future_source"] == "own rollout"]
        assert len(own) == 8
        assert all(c["recorded_frames"] == 8 for c in own)
    else:  # the first plan's future is all recorded; the last one runs past the bag's end
        assert results["observations"][0]["candidates"][0]["recorded_frames"] == 8
        assert results["observations"][-1]["candidates"][0]["recorded_frames"] < 8


def test_a_horizon_past_the_model_window_chains_windows(tmp_path: Path) -> None:
    bag = REPO / "bags" / "transfer_cube_clean_seed0002_candidates"
    if not bag.is_dir():
        pytest.skip("sample candidate bag not in this tree")
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=9)
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", horizon=20), predictor)
    assert (results["horizon"], results["model_window"]) == (20, 9)
    (item,) = results["observations"]
    own = [c for c in item["candidates"] if c["future_source"] == "own rollout"]
    assert all(c["frames"] == 20 and c["recorded_frames"] == 19 for c in own)
    # one batched call per plan length, then one call per distinct plan and later window (20
    # frames: windows 0-8, 8-16, 16-19; the recorded plan is shorter and is cut at its own
    # length); c00, c05, c06 and c07 agree up to frame 20, so they are one plan, predicted once
    from dreamx_phi_ros.predictor.chain import chain_windows

    same = [c for c in own if c["name"] in {f"candidates_c0{k}" for k in (0, 5, 6, 7)}]
    assert len({c["psnr_db"] for c in same}) == 1
    assert len({c["rank"] for c in same}) == 1
    later = sum(len(chain_windows(c["frames"], 9)) - 1 for c in item["candidates"]
                if c not in same[1:])
    assert predictor.calls.count(("predict", 1)) == later >= 2 * (len(own) - 3)
    with pytest.raises(ScoreError, match="--horizon 0"):
        ScoreConfig(bag=bag, out=tmp_path / "r2", horizon=0)


def _npz(path: Path, count: int = 2, **fields: object) -> Path:
    """A --candidates file of ``count`` 4-pose plans, with ``fields`` replacing or adding keys."""
    data: dict[str, object] = {"poses": np.tile(np.eye(4), (count, 2, 4, 1, 1)),
                               "grippers": np.zeros((count, 2, 4))}
    data.update(fields)
    np.savez(path, **data)  # type: ignore[arg-type]
    return path


def _bent() -> np.ndarray:
    poses = np.tile(np.eye(4), (2, 2, 4, 1, 1))
    poses[1, 0, 2, 0, 0] = 2.0  # a scaled axis: not a rotation
    return poses


def _with_nan() -> np.ndarray:
    poses = np.tile(np.eye(4), (2, 2, 4, 1, 1))
    poses[0, 1, 3, 1, 3] = np.nan
    return poses


@pytest.mark.parametrize(("fields", "message"), [
    ({"names": np.array(["a", "a"])}, r"names \['a', 'a'\] repeat"),
    ({"names": np.array(["a"])}, "1 names for 2 plans"),
    ({"names": np.array(["a", "b/c"])}, r"names \['b/c'\] are not ROS name tokens"),
    ({"names": np.array(["a", "0b"])}, r"names \['0b'\] are not ROS name tokens"),
    ({"names": np.array(["a", "recorded"])}, r"names \['recorded'\] are plan groups of the bag"),
    ({"period_s": 0.0}, "period_s = 0.0; expected a positive"),
    ({"grippers": np.full((2, 2, 4), 7.0)}, r"plan 'file_0': gripper openings span \[7.000"),
    ({"poses": _with_nan()}, "plan 'file_0' holds NaN"),
    ({"poses": _bent()}, "plan 'file_1': the poses are not rigid transforms"),
])
def test_a_bad_candidates_file_is_named_before_any_prediction(
        tmp_path: Path, fields: dict[str, object], message: str) -> None:
    bag = tmp_path / "demo"
    write_bag(bag, candidates=False)
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    with pytest.raises(ScoreError, match=message):
        score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", limit=1,
                              candidates_file=_npz(tmp_path / "c.npz", **fields)), predictor)
    assert predictor.calls == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz", "demo"]


class RowDependent(EncodingPredictor):
    """Each batch row comes out a little different, as a model's batches of another size (its
    max_batch chunks) round differently."""

    def predict_many(self, frame: np.ndarray, instruction: str, poses: np.ndarray,
                     grippers: np.ndarray, *, seed: int = 0, steps: int | None = None
                     ) -> np.ndarray:
        out = super().predict_many(frame, instruction, poses, grippers, seed=seed, steps=steps)
        out[..., 2] += np.arange(len(out), dtype=np.uint8)[:, None, None, None]
        return out


def test_equal_scores_share_a_rank(tmp_path: Path) -> None:
    bag = tmp_path / "demo"
    write_bag(bag, candidates=False)
    file = _npz(tmp_path / "c.npz", names=np.array(["same_a", "same_b"]))  # two identical plans
    predictor = RowDependent(image_size=(12, 16), max_frames=5)
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", limit=1, candidates_file=file),
                        predictor)
    ranks = {c["name"]: c["rank"] for c in results["observations"][0]["candidates"]}
    assert ranks["same_a"] == ranks["same_b"]
    assert sorted(ranks.values()) in ([1, 1, 3], [1, 2, 2])
    # one call per plan length (the recorded plan has 5 poses, the file's 4), and the identical
    # plans are predicted once, so they tie whatever rows a model's batches round alike
    assert predictor.calls == [("predict_many", 1)] * 2


def test_the_observation_is_the_last_frame_at_or_before_the_plan_stamp() -> None:
    from dreamx_phi_ros.scoring.replay import Recording

    before, after = np.zeros((2, 2, 3), np.uint8), np.ones((2, 2, 3), np.uint8)
    recording = Recording(camera_topic="/c", stamps_ns=[940, 1040], frames=[before, after])
    assert recording.frame_near(1000, 50) is after  # the nearest, for a recorded future
    assert recording.observation_at(1000, 100) is before  # never a frame from after the stamp
    assert recording.observation_at(1000, 50) is None  # 60 ns before: outside the tolerance
    assert recording.observation_at(1040, 0) is after
    assert recording.observation_at(900, 500) is None


def test_a_report_video_lasts_as_long_as_its_plan(tmp_path: Path) -> None:
    import av

    from dreamx_phi_ros.scoring.report import write_mp4

    frames = np.zeros((17, 12, 16, 3), np.uint8)
    write_mp4(tmp_path / "v.mp4", frames, 10 / 3)  # a 0.3 s plan period
    with av.open(str(tmp_path / "v.mp4")) as container:
        stream = container.streams.video[0]
        assert float(stream.average_rate) == pytest.approx(10 / 3, rel=1e-3)
        decoded = sum(1 for _ in container.decode(stream))
    assert decoded == 17


def test_plans_that_are_all_refused_are_named_with_their_reason(tmp_path: Path) -> None:
    bag = tmp_path / "demo"
    write_bag(bag, candidates=False)
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    from dreamx_phi_ros.scoring import score as score_module

    real = score_module.read_recording

    def in_base_link(*args: object, **kwargs: object) -> object:  # plans in another frame
        return real(*args, **{**kwargs, "frame_id": "base_link"})  # type: ignore[arg-type]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(score_module, "read_recording", in_base_link)
        with pytest.raises(ScoreError, match=r"all 3 plans were refused \(wrong_frame\); the "
                                             r"first: .*world"):
            score_bag(ScoreConfig(bag=bag, out=tmp_path / "r"), predictor)
    assert predictor.calls == []


def test_an_npy_file_a_non_finite_time_and_a_near_rigid_pose(tmp_path: Path) -> None:
    bag = tmp_path / "demo"
    write_bag(bag, candidates=False)
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    np.save(tmp_path / "plans.npy", np.zeros((2, 2, 4, 4, 4)))
    with pytest.raises(ScoreError, match=r"plans.npy: expected an .npz with poses and grippers "
                                         r"\(one ndarray, not an .npz archive"):
        score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", candidates_file=tmp_path / "plans.npy"),
                  predictor)
    cv2.imwrite(str(tmp_path / "plans.jpg"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ScoreError, match=r"plans.jpg: expected an .npz with poses and grippers "
                                         r"\(the file starts with b'\\xff\\xd8.*not as an .npz"):
        score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", candidates_file=tmp_path / "plans.jpg"),
                  predictor)
    with pytest.raises(ScoreError, match="--at nan: expected a finite time"):
        ScoreConfig(bag=bag, out=tmp_path / "r", at_s=(float("nan"),))
    poses = np.tile(np.eye(4), (1, 2, 4, 1, 1))
    poses[..., 3, 3] = 1 + 5e-5  # within the file tolerance, not within the model's
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", limit=1,
                                    candidates_file=_npz(tmp_path / "c.npz", count=1, poses=poses)),
                        predictor)
    assert {c["name"] for c in results["observations"][0]["candidates"]} == {"file_0", "recorded"}


def test_two_plan_groups_of_one_name_and_a_damaged_bag_are_clear_errors(tmp_path: Path) -> None:
    from dreamx_phi_ros.scoring.replay import _checked, read_recording

    def damaged() -> Iterator[tuple[object, int, bytes]]:  # as rosbags' storage plugins fail
        yield object(), T0, b""
        raise struct.error("unpack requires a buffer of 8 bytes")

    messages = _checked(damaged(), tmp_path / "demo")
    next(messages)
    with pytest.raises(ReplayError, match=r"bag .*demo: reading its messages failed \(error: "
                                          r"unpack requires .*truncated or damaged"):
        next(messages)
    clash = tmp_path / "clash"
    writer = Writer(clash, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    header = make_header(T0, "world", "rosbags")
    for prefix in ("/a/b/", "/a_b/"):
        for arm in ("left", "right"):
            conn = writer.add_connection(f"{prefix}plan/{arm}", "geometry_msgs/msg/PoseArray",
                                         typestore=STORE)
            writer.write(conn, T0, STORE.serialize_cdr(
                matrices_to_posearray(_poses([0.0] * 5), header=header, flavour="rosbags"),
                "geometry_msgs/msg/PoseArray"))
        conn = writer.add_connection(f"{prefix}plan/gripper", "trajectory_msgs/msg/JointTrajectory",
                                     typestore=STORE)
        writer.write(conn, T0, STORE.serialize_cdr(arrays_to_jointtrajectory(
            ["left", "right"], np.full((5, 2), 0.5), np.arange(5) * 0.1, stamp_ns=T0,
            frame_id="world", flavour="rosbags"), "trajectory_msgs/msg/JointTrajectory"))
    conn = writer.add_connection("/observation/angle/image", "sensor_msgs/msg/Image",
                                 typestore=STORE)
    writer.write(conn, T0, STORE.serialize_cdr(array_to_image(
        np.zeros((24, 32, 3), np.uint8), "rgb8", header=make_header(T0, "c", "rosbags"),
        flavour="rosbags"), "sensor_msgs/msg/Image"))
    writer.close()
    with pytest.raises(ReplayError, match=r"plan groups /a/b/ and /a_b/ would both be named 'a_b'"):
        read_recording(clash, camera="angle", image_size=(12, 16), max_frames=5)


@pytest.mark.parametrize("topic", ["/observation/angle/image", "/plan/left", "/plan/gripper",
                                   "/candidates/1/plan/right", "/instruction"])
def test_a_topic_of_another_type_is_named(tmp_path: Path, topic: str) -> None:
    bag = tmp_path / "demo"
    write_bag(bag, retype=topic)
    predictor = EncodingPredictor(image_size=(12, 16), max_frames=5)
    with pytest.raises(ReplayError, match=rf"bag .*demo: {topic} carries std_msgs/msg/Int32; "
                                          r"expected \w+/msg/\w+"):
        score_bag(ScoreConfig(bag=bag, out=tmp_path / "r"), predictor)
    assert predictor.calls == []


def test_a_plan_with_a_repeated_part_is_refused_not_mixed(tmp_path: Path) -> None:
    bag = tmp_path / "demo"
    write_bag(bag, repeat="/plan/right")
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", limit=0),
                        EncodingPredictor(image_size=(12, 16), max_frames=5))
    (refused,) = results["refused_plans"]
    assert (refused["group"], refused["stamp_ns"], refused["reason"]) == (
        "recorded", T0, "duplicate_part")
    assert "/plan/right has two messages with this stamp" in refused["detail"]
    first = results["observations"][0]
    assert first["stamp_ns"] == T0
    assert [c["name"] for c in first["candidates"]] == ["candidates_1"]


def test_the_instruction_is_the_one_logged_before_the_plan_on_the_log_clock(tmp_path: Path
                                                                              ) -> None:
    """`ros2 bag record` logs wall time while a graph on simulation time stamps its headers."""
    wall = 1_700_000_000_000_000_000  # log time = header stamp + this
    bag = tmp_path / "recorded"
    writer = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns: dict[str, object] = {}

    def put(topic: str, kind: str, log: int, msg: object) -> None:
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, kind, typestore=STORE)
        writer.write(conns[topic], log, STORE.serialize_cdr(msg, kind))

    string = STORE.types["std_msgs/msg/String"]
    put("/instruction", "std_msgs/msg/String", wall + T0, string(data="pick"))
    put("/instruction", "std_msgs/msg/String", wall + T0 + 6 * PERIOD_NS, string(data="place"))
    for i in range(12):
        stamp = T0 + i * PERIOD_NS
        put("/observation/angle/image", "sensor_msgs/msg/Image", wall + stamp, array_to_image(
            np.zeros((24, 32, 3), np.uint8), "rgb8",
            header=make_header(stamp, "angle_optical", "rosbags"), flavour="rosbags"))
        if i % 4 == 0:
            header = make_header(stamp, "world", "rosbags")
            for arm in ("left", "right"):
                put(f"/plan/{arm}", "geometry_msgs/msg/PoseArray", wall + stamp,
                    matrices_to_posearray(_poses([0.0] * 5), header=header, flavour="rosbags"))
            put("/plan/gripper", "trajectory_msgs/msg/JointTrajectory", wall + stamp,
                arrays_to_jointtrajectory(["left", "right"], np.full((5, 2), 0.5),
                                          np.arange(5) * 0.1, stamp_ns=stamp, frame_id="world",
                                          flavour="rosbags"))
    writer.close()
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", limit=0),
                        EncodingPredictor(image_size=(12, 16), max_frames=5))
    assert [o["instruction"] for o in results["observations"]] == ["pick", "pick", "place"]


def test_plans_of_different_lengths_rank_on_the_frames_they_share(tmp_path: Path) -> None:
    class Drifting(EncodingPredictor):
        """Frames 1-2 close to the recorded future, later frames far off, whatever the plan."""

        def _rollout(self, frame: np.ndarray, poses: np.ndarray) -> np.ndarray:
            out = super()._rollout(frame, poses)
            for k in range(out.shape[0]):
                out[k] = 0
                out[k, ..., 0] = int(frame[0, 0, 0]) + k * 10 + (2 if k <= 2 else 40)
            return out

    bag = tmp_path / "demo"
    write_bag(bag, candidates=False)  # the recorded plan: 5 poses
    file = _npz(tmp_path / "c.npz", count=1, poses=np.tile(np.eye(4), (1, 2, 3, 1, 1)),
                grippers=np.zeros((1, 2, 3)), names=np.array(["short"]))
    results = score_bag(ScoreConfig(bag=bag, out=tmp_path / "r", limit=1, candidates_file=file),
                        Drifting(image_size=(12, 16), max_frames=5))
    (item,) = results["observations"]
    by_name = {c["name"]: c for c in item["candidates"]}
    assert item["psnr_ranked_frames"] == 2
    # its own mean is higher (no far-off frames), but on frames 1-2 the two predict alike
    assert by_name["short"]["psnr_db"] > by_name["recorded"]["psnr_db"]
    assert by_name["short"]["rank"] == by_name["recorded"]["rank"] == 1


def test_plans_without_an_image_are_listed_and_an_observation_with_nothing_recorded_is_unranked(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Camera images from frame 2 to 11; plans at frames 0 (no image yet), 4 and 11 (nothing
    recorded after it: no goal and no future to rank by)."""
    bag = tmp_path / "late_camera"
    writer = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns: dict[str, object] = {}

    def put(topic: str, kind: str, stamp: int, msg: object) -> None:
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, kind, typestore=STORE)
        writer.write(conns[topic], stamp, STORE.serialize_cdr(msg, kind))

    for i in range(12):
        stamp = T0 + i * PERIOD_NS
        if i >= 2:
            put("/observation/angle/image", "sensor_msgs/msg/Image", stamp, array_to_image(
                np.full((24, 32, 3), i * 10, np.uint8), "rgb8",
                header=make_header(stamp, "angle_optical", "rosbags"), flavour="rosbags"))
        if i in (0, 4, 11):
            header = make_header(stamp, "world", "rosbags")
            for arm in ("left", "right"):
                put(f"/plan/{arm}", "geometry_msgs/msg/PoseArray", stamp,
                    matrices_to_posearray(_poses([0.0] * 5), header=header, flavour="rosbags"))
            put("/plan/gripper", "trajectory_msgs/msg/JointTrajectory", stamp,
                arrays_to_jointtrajectory(["left", "right"], np.full((5, 2), 0.5),
                                          np.arange(5) * 0.1, stamp_ns=stamp, frame_id="world",
                                          flavour="rosbags"))
    writer.close()
    out = tmp_path / "r"
    results = score_bag(ScoreConfig(bag=bag, out=out, limit=0),
                        EncodingPredictor(image_size=(12, 16), max_frames=5))
    assert results["plans_without_image"] == [{"stamp_ns": T0, "time_s": -0.2}]
    assert "1 plan stamp(s) of" in capsys.readouterr().err
    assert [(o["stamp_ns"], o["ranked"]) for o in results["observations"]] == [
        (T0 + 4 * PERIOD_NS, True), (T0 + 11 * PERIOD_NS, False)]
    assert json.loads((out / "results.json").read_text())["plans_without_image"][0]["stamp_ns"] == T0
    assert (out / "index.html").read_text().count("Not ranked") == 1


def test_a_negative_observation_time_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ScoreError, match=r"--at -1.0: expected a finite time in seconds, 0 or more"):
        ScoreConfig(bag=tmp_path / "b", out=tmp_path / "r", at_s=(-1.0,))
