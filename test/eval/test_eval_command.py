"""`dreamx-phi eval`: metrics, the action-blind baseline and an end-to-end run on a tiny subset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dreamx_phi_ros.evaluation.candidates import CandidateSet, candidate_figures, read_candidate_set
from dreamx_phi_ros.evaluation.config import EvalConfig, EvalError
from dreamx_phi_ros.evaluation.metrics import object_psnr, psnr, ratio_interval, ssim
from dreamx_phi_ros.evaluation.models import action_blind
from dreamx_phi_ros.evaluation.report import bars

BAGS = Path(__file__).resolve().parents[2] / "bags"
CANDIDATES = BAGS / "transfer_cube_clean_seed0002_candidates"
NO_VAE = EvalConfig(autoencoded=False)  # the test doubles below predict without an autoencoder


def test_psnr_and_ssim_against_hand_values() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (2, 24, 32, 3), dtype=np.uint8)
    assert np.all(psnr(a, a) == 100.0)
    np.testing.assert_allclose(ssim(a, a), 1.0, atol=1e-9)
    b = a.astype(np.int16)
    b[0] += 10  # MSE 100 where not clipped
    b = np.clip(b, 0, 255).astype(np.uint8)
    mse = ((a[0].astype(float) - b[0]) ** 2).mean()
    assert psnr(b, a)[0] == pytest.approx(10 * np.log10(255**2 / mse))
    noisy = np.clip(a + rng.normal(0, 40, a.shape), 0, 255).astype(np.uint8)
    assert ssim(noisy, a).max() < 0.9
    with pytest.raises(EvalError, match="shapes differ"):
        psnr(a, a[:1])


def _wang_ssim(x: np.ndarray, y: np.ndarray) -> float:
    """SSIM of one (H, W) channel as Wang et al.'s code computes it: an 11x11 Gaussian window of
    sigma 1.5 slid over the positions where it lies inside the image ('valid'), its mean."""
    g = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()

    def filt(a: np.ndarray) -> np.ndarray:
        return np.einsum("ijkl,kl->ij", np.lib.stride_tricks.sliding_window_view(a, (11, 11)), w)

    x, y = x.astype(np.float64), y.astype(np.float64)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    mx, my = filt(x), filt(y)
    vx, vy, cxy = filt(x * x) - mx**2, filt(y * y) - my**2, filt(x * y) - mx * my
    return float((((2 * mx * my + c1) * (2 * cxy + c2))
                  / ((mx**2 + my**2 + c1) * (vx + vy + c2))).mean())


def test_ssim_is_wang_et_al_over_the_windows_inside_the_frame() -> None:
    rng = np.random.default_rng(3)
    true = rng.integers(0, 256, (2, 30, 40, 3), dtype=np.uint8)
    pred = np.clip(true + rng.normal(0, 25, true.shape), 0, 255).astype(np.uint8)
    pred[1, :6] = true[1, :6] // 2  # a difference along the border, which padding would soften
    expected = [np.mean([_wang_ssim(pred[k, ..., c], true[k, ..., c]) for c in range(3)])
                for k in range(2)]
    np.testing.assert_allclose(ssim(pred, true), expected, rtol=1e-9)
    with pytest.raises(EvalError, match="11x11"):
        ssim(pred[:, :10], true[:, :10])


def test_object_psnr_counts_only_the_grown_mask() -> None:
    true = np.zeros((1, 10, 10, 3), np.uint8)
    pred = true.copy()
    pred[0, 0, 0] = 255  # far from the object: not counted
    mask = np.zeros((1, 10, 10), bool)
    mask[0, 5, 5] = True
    assert object_psnr(pred, true, mask, margin=1) == pytest.approx(100.0)
    pred[0, 4, 4] = 255  # inside the grown 3x3 square: 1 of 9 pixels, all channels
    assert object_psnr(pred, true, mask, margin=1) == pytest.approx(10 * np.log10(9))
    assert object_psnr(pred, true, mask, margin=0) == pytest.approx(100.0)
    assert object_psnr(pred, true, np.zeros_like(mask)) is None


def test_eval_config_rejects_bad_values() -> None:
    with pytest.raises(EvalError, match="teacher_steps=0"):
        EvalConfig(teacher_steps=0)


def _tiny_predictor_with_live_branch(gripper_tokens: bool = False) -> object:
    import dataclasses

    from model.config import preset
    from model.predictor import Predictor

    cfg = preset("tiny")
    cfg = dataclasses.replace(cfg, action=dataclasses.replace(cfg.action,
                                                              gripper_tokens=gripper_tokens))
    p = Predictor.from_config(cfg, seed=0)
    torch.manual_seed(1)
    with torch.no_grad():
        for name, m in p.transformer.named_modules():
            if name.endswith("action_branch"):
                for layer in (m.to_out, m.gripper):
                    layer.weight.normal_(0, 0.5)
            elif name.endswith("gripper_tokens"):
                m.to_out.weight.normal_(0, 0.5)
    return p


@pytest.mark.parametrize("gripper_tokens", [False, True])
def test_action_blind_ignores_the_plan(gripper_tokens: bool) -> None:
    p = _tiny_predictor_with_live_branch(gripper_tokens)
    blind = action_blind(p)
    frame = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    poses = np.tile(np.eye(4), (2, 9, 1, 1))
    other = poses.copy()
    other[1, :, 0, 3] = np.linspace(0, 0.3, 9)
    g = np.zeros((2, 9))
    a = p.predict(frame, "pick", poses, g)  # type: ignore[attr-defined]
    b = p.predict(frame, "pick", other, g + 1)  # type: ignore[attr-defined]
    assert np.abs(a.astype(int) - b).max() > 0  # the live branch sees the plan
    ba = blind.predict(frame, "pick", poses, g)
    bb = blind.predict(frame, "pick", other, g + 1)
    np.testing.assert_array_equal(ba, bb)  # the blind copy does not
    assert np.abs(p.predict(frame, "pick", poses, g) - a.astype(int)).max() == 0  # original intact


def test_candidate_set_reader_on_the_sample_bag() -> None:
    cs = read_candidate_set(CANDIDATES, "angle")
    K = len(cs.kinds)
    assert K >= 7
    assert cs.kinds[0] == "nominal"
    assert cs.poses.shape[:3] == (K, 2, cs.frames.shape[1])
    assert cs.grippers.shape == (K, 2, cs.frames.shape[1])
    np.testing.assert_array_equal(cs.frames[0, 0], cs.frames[1, 0])  # same start state
    assert cs.success[cs.kinds.index("nominal")]
    assert not cs.success[cs.kinds.index("wrong_arm")]


class _Replay:
    """A stand-in predictor: returns given videos, per plan (oracle) or one for all (blind)."""

    max_frames = 5
    image_size = (8, 8)

    def __init__(self, videos: np.ndarray, blind: bool) -> None:
        self.videos, self.blind = videos, blind

    def predict_many(self, frame: np.ndarray, instruction: str, poses: np.ndarray,
                     grippers: np.ndarray, seed: int = 0, steps: int | None = None) -> np.ndarray:
        K = poses.shape[0]
        T = poses.shape[2]
        return np.stack([self.videos[0, :T]] * K) if self.blind else self.videos[:K, :T]


def _still_set(frames: np.ndarray, kinds: list[str], success: np.ndarray) -> CandidateSet:
    """A candidate set of the given true futures (K, N, H, W, 3) whose plans hold every pose."""
    K, N = frames.shape[:2]
    return CandidateSet(name="s", frame=frames[0, 0], instruction="x", kinds=kinds,
                        success=success, poses=np.broadcast_to(np.eye(4), (K, 2, N, 4, 4)).copy(),
                        grippers=np.zeros((K, 2, N)), frames=frames)


def test_faithfulness_is_one_for_an_oracle_and_one_half_for_a_blind_model() -> None:
    rng = np.random.default_rng(0)
    K, N = 3, 5
    frames = rng.integers(0, 256, (K, N, 8, 8, 3), dtype=np.uint8)
    frames[:, 0] = frames[0, 0]  # one start state
    cs = _still_set(frames, ["nominal", "wrong_arm", "stop_short"], np.array([True, False, False]))
    oracle = candidate_figures(_Replay(frames, blind=False), [cs], NO_VAE,
                               show_progress=False)
    assert oracle["faithfulness"] == 1.0
    assert oracle["faithfulness_interval"] is None  # one set: nothing to resample
    assert oracle["pairs"] == K * (K - 1)
    assert oracle["plan_choice_success"] == 1.0
    assert oracle["random_choice_success"] == pytest.approx(1 / 3)
    assert oracle["lookalike_choice_success"] == 1.0  # only the goal itself looks like the goal
    assert oracle["sets"][0]["lookalikes"] == ["nominal"]
    blind = candidate_figures(_Replay(frames, blind=True), [cs], NO_VAE,
                              show_progress=False)
    assert blind["faithfulness"] == 0.5  # each ordered pair (i, j) and (j, i): exactly one wins
    by_kind = blind["faithfulness_by_kind"]
    assert by_kind["nominal"] == {"faithful": 2, "pairs": 2, "rate": 1.0}  # it predicts nominal
    assert sum(t["pairs"] for t in by_kind.values()) == blind["pairs"]


def test_frames_shortens_the_faithfulness_window(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(1)
    K, N = 2, 5
    frames = np.repeat(rng.integers(0, 256, (1, N, 8, 8, 3), dtype=np.uint8), K, axis=0)
    frames[1, 3:] = 255 - frames[0, 3:]  # the two futures part only after frame 2
    cs = _still_set(frames, ["nominal", "wrong_arm"], np.array([True, False]))
    whole = candidate_figures(_Replay(frames, blind=False), [cs], NO_VAE,
                              show_progress=False)
    assert whole["pairs"] == 2
    first3 = candidate_figures(_Replay(frames, blind=False), [cs],
                               EvalConfig(frames=3, autoencoded=False),
                               show_progress=False)
    assert first3["pairs"] == 0
    assert first3["pairs_skipped_similar_truth"] == 2
    with pytest.raises(EvalError, match="frames=1"):
        EvalConfig(frames=1)

    from dreamx_phi_ros.cli import main
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    tiny = preset("tiny")
    save_checkpoint(tmp_path / "tiny", build_model(tiny, seed=0))
    assert main(["eval", "--student", str(tmp_path / "tiny"), "--candidates", str(CANDIDATES),
                 "--frames", str(tiny.max_frames + 4), "--out", str(tmp_path / "e"),
                 "--no-progress"]) == 2
    assert f"at most max_frames = {tiny.max_frames}" in capsys.readouterr().err


def test_lookalikes_are_candidates_whose_true_frame_t_matches_the_goal() -> None:
    rng = np.random.default_rng(1)
    K, N = 3, 5
    frames = rng.integers(0, 256, (K, N, 8, 8, 3), dtype=np.uint8)
    frames[:, 0] = frames[0, 0]
    frames[2, -1] = frames[0, -1]  # a failing plan that only differs before the horizon's end
    cs = _still_set(frames, ["nominal", "grasp_offset", "stop_short"], np.array([True, False, False]))
    out = candidate_figures(_Replay(frames, blind=False), [cs], NO_VAE, show_progress=False)
    assert out["sets"][0]["lookalikes"] == ["nominal", "stop_short"]
    assert out["lookalike_choice_success"] == 0.5
    assert out["lookalikes_per_set"] == 2.0
    # true futures: stop_short ends exactly as the goal does, a tie the choice shares
    assert out["sets"][0]["lookalike_chosen"] == ["nominal", "stop_short"]
    assert out["lookalike_model_choice_success"] == 0.5
    for bad in (0.0, 101.0):
        with pytest.raises(EvalError, match="lookalike_psnr"):
            EvalConfig(lookalike_psnr=bad)


def test_the_model_among_look_alikes_ignores_an_unlike_success() -> None:
    """A model that predicts nominal's future for high_meet (an unlike success) and for the
    failing look-alike wins the whole set's choice, but not the choice among look-alikes."""
    rng = np.random.default_rng(4)
    K, N = 3, 5
    frames = rng.integers(0, 256, (K, N, 8, 8, 3), dtype=np.uint8)
    frames[:, 0] = frames[0, 0]
    frames[1, -1] = frames[0, -1]  # late_close ends as the goal does (the cube aside)
    frames[1, -1, 0, 0] ^= 1
    predicted = frames.copy()
    predicted[0] = 255 - frames[0]  # nominal's prediction is wrong
    predicted[1] = frames[0]  # late_close's comes out nearly as the goal's future ...
    predicted[1, -1, 0, 0] ^= 2
    predicted[2] = frames[0]  # ... and high_meet's exactly so, though its true future is unlike
    cs = _still_set(frames, ["nominal", "late_close", "high_meet"], np.array([True, False, True]))
    out = candidate_figures(_Replay(predicted, blind=False), [cs], NO_VAE,
                            show_progress=False)
    entry = out["sets"][0]
    assert entry["lookalikes"] == ["nominal", "late_close"]
    assert entry["chosen"] == ["high_meet"]
    assert out["plan_choice_success"] == 1.0
    assert entry["lookalike_chosen"] == ["late_close"]
    assert out["lookalike_model_choice_success"] == 0.0
    assert out["lookalike_choice_success"] == 0.5
    from dreamx_phi_ros.evaluation.report import markdown

    assert "model's first among those look-alikes (telling a held grasp from a missed one) | 0.0 %" \
        in markdown({"candidates": out})


def test_plan_choice_shares_a_tie_and_the_true_futures_give_the_perfect_predictor() -> None:
    from dreamx_phi_ros.evaluation.candidates import choose

    assert choose([20.0, 25.0, 25.0], np.array([True, True, False])) == ([1, 2], 0.5)
    assert choose([30.0, 25.0, 25.0], np.array([True, False, False])) == ([0], 1.0)
    rng = np.random.default_rng(2)
    K, N = 3, 5
    frames = rng.integers(0, 256, (K, N, 8, 8, 3), dtype=np.uint8)
    frames[:, 0] = frames[0, 0]
    frames[2] = frames[0]  # stop_short: the goal's own plan over the window, it fails later
    poses = np.broadcast_to(np.eye(4), (K, 2, N, 4, 4)).copy()
    poses[1, :, 1:, 0, 3] = 0.05  # grasp_offset departs within the window
    cs = CandidateSet(name="s", frame=frames[0, 0], instruction="x",
                      kinds=["nominal", "grasp_offset", "stop_short"],
                      success=np.array([True, False, False]), poses=poses,
                      grippers=np.zeros((K, 2, N)), frames=frames)
    out = candidate_figures(_Replay(frames, blind=False), [cs], NO_VAE, show_progress=False)
    entry = out["sets"][0]
    assert entry["same_plan_as_goal"] == ["nominal", "stop_short"]
    assert entry["chosen"] == ["nominal", "stop_short"]  # identical futures: a coin flip
    assert out["plan_choice_success"] == 0.5  # not 1.0 because nominal happens to be listed first
    assert out["oracle_choice_success"] == 0.5
    assert entry["oracle_chosen"] == ["nominal", "stop_short"]
    # without the goal's plan and its twin, only grasp_offset is left: it fails, as does random
    assert entry["without_goal_chosen"] == ["grasp_offset"]
    assert (out["without_goal_choice_success"], out["without_goal_random_success"]) == (0.0, 0.0)
    assert out["without_goal_sets"] == 1
    assert out["without_goal_ratio_interval"] is None


class _TrueFutures:
    """A perfect predictor with a short window: reads the candidate (pose y) and the time (pose
    z) off the plan and returns those true frames, so that chaining is needed past its window."""

    max_frames = 3
    image_size = (8, 8)
    name = "true futures"

    def __init__(self, frames: np.ndarray) -> None:
        self.frames = frames

    def predict(self, frame: np.ndarray, instruction: str, poses: np.ndarray,
                grippers: np.ndarray, *, seed: int = 0, steps: int | None = None) -> np.ndarray:
        return self.predict_many(frame, instruction, poses[None], grippers[None], seed=seed)[0]

    def predict_many(self, frame: np.ndarray, instruction: str, poses: np.ndarray,
                     grippers: np.ndarray, *, seed: int = 0, steps: int | None = None
                     ) -> np.ndarray:
        assert poses.shape[2] <= self.max_frames
        k = poses[:, 0, 0, 1, 3].astype(int)
        t = poses[0, 0, :, 2, 3].astype(int)
        return self.frames[k][:, t]


def test_plan_choice_at_the_episode_end_chains_windows_past_a_look_alike() -> None:
    rng = np.random.default_rng(3)
    K, N = 3, 5
    frames = rng.integers(0, 256, (K, N, 8, 8, 3), dtype=np.uint8)
    frames[:, 0] = frames[0, 0]
    frames[2, 2] = frames[0, 2]  # stop_short looks like the goal at the window's end (frame 2)
    poses = np.broadcast_to(np.eye(4), (K, 2, N, 4, 4)).copy()
    poses[:, 0, :, 1, 3] = np.arange(K)[:, None]
    poses[:, 0, :, 2, 3] = np.arange(N)[None, :]
    cs = CandidateSet(name="s", frame=frames[0, 0], instruction="x",
                      kinds=["nominal", "grasp_offset", "stop_short"],
                      success=np.array([True, False, False]), poses=poses,
                      grippers=np.zeros((K, 2, N)), frames=frames)
    model = _TrueFutures(frames)
    out = candidate_figures(model, [cs], NO_VAE, show_progress=False)
    entry = out["sets"][0]
    assert entry["horizon"] == N
    assert out["choice_horizons"] == [N]
    assert entry["chosen"] == ["nominal"]
    assert out["plan_choice_success"] == 1.0
    assert entry["window"]["chosen"] == ["nominal", "stop_short"]
    assert out["window_plan_choice_success"] == 0.5
    assert out["chained_psnr_by_frame"] == [100.0] * N  # the chain carried the true frames
    one = candidate_figures(model, [cs], EvalConfig(choice_horizon=3, autoencoded=False),
                            show_progress=False)
    assert one["plan_choice_success"] == 0.5
    assert one["sets"][0]["horizon"] == 3
    assert one["chained_psnr_by_frame"] is None
    with pytest.raises(EvalError, match="choice_horizon=1"):
        EvalConfig(choice_horizon=1)


def test_markdown_has_no_empty_frame_table_when_only_candidates_were_evaluated() -> None:
    from dreamx_phi_ros.evaluation.report import markdown

    text = markdown({"candidates": {"faithfulness": 0.5, "faithful_pairs": 1, "pairs": 2,
                                    "plan_choice_success": None}})
    assert "| method |" not in text
    assert "| action faithfulness | 50.0 % (1/2 pairs) |" in text


def test_ratio_interval_collapses_on_identical_sets_and_widens_with_fewer() -> None:
    assert ratio_interval([1.0, 1.0, 1.0], [0.25, 0.25, 0.25]) == pytest.approx((4.0, 4.0))
    assert ratio_interval([1.0], [0.5]) is None
    # six of eighteen sets chosen right at random odds of a quarter: 1.33x, but every draw
    # keeps a set's two figures together, so the interval is the resampled sets' spread
    chosen, odds = [1.0] * 6 + [0.0] * 12, [0.25] * 18
    low, high = ratio_interval(chosen, odds)
    assert low < 4 / 3 < high
    assert 0.4 < low < 0.8
    assert 1.8 < high < 2.4
    low3, high3 = ratio_interval(chosen * 3, odds * 3)  # three times the sets: narrower
    assert low < low3 < 4 / 3 < high3 < high
    assert ratio_interval(chosen, odds) == (low, high)  # seeded: the same sets, the same interval
    # faithfulness: faithful pairs over pairs, pooled per draw, so a set with more pairs
    # weighs more; every draw lies between the worst and the best set's rate
    low_f, high_f = ratio_interval([6.0, 3.0, 5.0], [6.0, 6.0, 6.0])
    assert 0.5 <= low_f < 14 / 18 < high_f <= 1.0
    assert ratio_interval([2.0, 2.0], [2.0, 4.0])[0] >= 0.5
    with pytest.raises(EvalError, match="one of each per set"):
        ratio_interval([1.0, 0.0], [0.5])
    with pytest.raises(EvalError, match="level"):
        ratio_interval(chosen, odds, level=95)


def test_bars_are_checked_not_adjusted() -> None:
    results = {"frame_quality": {"student": {"psnr_future_mean": 25.0},
                                 "copy": {"psnr_future_mean": 24.0},
                                 "blind": {"psnr_future_mean": 22.0}},
               "candidates": {"faithfulness": 0.9, "faithfulness_interval": [0.85, 0.95],
                              "plan_choice_success": 0.5,
                              "random_choice_success": 0.3,
                              "plan_choice_ratio_interval": [0.9, 2.4]}}
    b = bars(results)
    assert not b["student PSNR - copy PSNR"]["met"]
    assert b["student PSNR - blind PSNR"]["met"]
    assert b["action faithfulness"]["met"]
    assert b["action faithfulness"]["measured"] == "90.0 % (95 % interval 85.0 % to 95.0 %)"
    # the measured ratio decides, not the interval's upper end
    assert not b["plan choice vs random"]["met"]
    assert b["plan choice vs random"]["measured"] == "1.67x (95 % interval 0.90x to 2.40x)"


@pytest.mark.slow
def test_held_out_clips_without_masks_or_without_the_camera(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main
    from dreamx_phi_ros.evaluation.frames import held_out_clips

    topics = tmp_path / "topics.yaml"
    topics.write_text("fps: 10\ncameras:\n  angle:\n    image: {topics: "
                      "[/observation/angle/image/compressed]}\n")
    assert main(["convert", str(BAGS / "transfer_cube_clean_seed0000"), "--out",
                 str(tmp_path / "ds"), "--config", str(topics), "--workers", "1"]) == 0
    clips = held_out_clips(tmp_path / "ds", EvalConfig(clips=2), frames=9)
    assert len(clips) == 2
    assert all(c.mask is None and c.frames.shape[0] == 9 for c in clips)
    commanded = held_out_clips(tmp_path / "ds", EvalConfig(clips=2, plan_poses="action"), frames=9)
    assert [(c.episode, c.start) for c in commanded] == [(c.episode, c.start) for c in clips]
    assert not np.allclose(commanded[1].poses, clips[1].poses)  # commanded, not measured
    np.testing.assert_array_equal(commanded[1].frames, clips[1].frames)
    with pytest.raises(EvalError, match="plan_poses='planned' is not valid"):
        EvalConfig(plan_poses="planned")  # type: ignore[arg-type]
    with pytest.raises(EvalError, match="no video observation.images.top"):
        held_out_clips(tmp_path / "ds", EvalConfig(clips=2, camera="top"), frames=9)
    # The command reads the camera the student was trained on unless told otherwise.
    import dataclasses

    from model.checkpoint import build_model, save_checkpoint
    from model.config import TrainedOnConfig, preset

    parts = build_model(preset("tiny"), seed=0)
    parts.config = dataclasses.replace(parts.config, trained_on=TrainedOnConfig(cameras=("top",)))
    save_checkpoint(tmp_path / "top_model", parts)
    capsys.readouterr()
    assert main(["eval", "--student", str(tmp_path / "top_model"), "--dataset",
                 str(tmp_path / "ds"), "--clips", "1", "--out", str(tmp_path / "eval"),
                 "--no-progress"]) == 2
    assert "no video observation.images.top" in capsys.readouterr().err


def test_eval_runs_on_a_tiny_held_out_subset(tmp_path: Path) -> None:
    from dreamx_phi_ros.cli import main
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    topics = tmp_path / "topics.yaml"
    topics.write_text("fps: 10\ncameras:\n  angle:\n    image: {topics: "
                      "[/observation/angle/image/compressed]}\n"
                      "    mask: {topics: [/observation/angle/mask]}\n")
    assert main(["convert", str(BAGS / "transfer_cube_clean_seed0000"), "--out",
                 str(tmp_path / "ds"), "--config", str(topics), "--workers", "1"]) == 0
    save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    out = tmp_path / "eval"
    assert main(["eval", "--student", str(tmp_path / "tiny"), "--teacher", str(tmp_path / "tiny"),
                 "--teacher-steps", "2", "--dataset", str(tmp_path / "ds"), "--clips", "2",
                 "--candidates", str(CANDIDATES), "--out", str(out), "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    q = results["frame_quality"]
    assert set(q) >= {"student", "teacher", "copy", "blind", "vae"}
    assert len(q["student"]["psnr_per_frame"]) == 9
    assert len(results["frame_quality"]["clips"]) == 2
    assert q["copy"]["psnr_per_frame"][0] == 100.0  # frame 0 of copy is the observation itself
    assert q["student"]["clips_with_object_mask"] == 2  # the sample bag records the cube's mask
    assert 0.0 < q["copy"]["object_psnr_future_mean"] < 100.0  # the cube moves in these clips
    c = results["candidates"]
    assert c["pairs"] > 0
    assert 0.0 <= c["faithfulness"] <= 1.0
    assert sum(t["faithful"] for t in c["faithfulness_by_kind"].values()) == c["faithful_pairs"]
    assert 0.0 < c["random_choice_success"] < 1.0
    assert 0.0 <= c["lookalike_model_choice_success"] <= 1.0
    assert "model's first among those look-alikes" in (out / "results.md").read_text()
    assert 0.0 <= c["autoencoded_choice_success"] <= 1.0
    drawn = [s for s in c["sets"] if "autoencoded" in s]
    assert drawn
    assert all(len(s["autoencoded"]["scores"]) == len(s["kinds"]) for s in drawn)
    assert "through the model's VAE (the autoencoder's ceiling)" in (out / "results.md").read_text()
    for name in ("psnr_vs_horizon.png", "contact_sheet.png", "results.md"):
        assert (out / name).stat().st_size > 0
    assert "action faithfulness" in (out / "results.md").read_text()
    assert "object PSNR" in (out / "results.md").read_text()
    # Every input is at the 0.1 s of a model that records no frame period.
    assert results["frame_period_s"] == {"model": 0.1, "dataset": 0.1,
                                         "candidates": {CANDIDATES.name: 0.1}}


def test_inputs_at_another_frame_period_are_named(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from types import SimpleNamespace

    from dreamx_phi_ros.evaluation.command import frame_periods
    from model.config import TrainedOnConfig

    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps({"fps": 10}))
    five = SimpleNamespace(config=SimpleNamespace(trained_on=TrainedOnConfig(frame_period_s=0.2)))
    periods = frame_periods(five, Path("m"), tmp_path / "ds")
    assert periods == {"model": 0.2, "dataset": 0.1, "candidates": {}}
    assert f"dataset {tmp_path / 'ds'} has frames 0.1 s apart; m was trained on frames 0.2 s" in (
        capsys.readouterr().err)
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps({"fps": 0}))
    with pytest.raises(EvalError, match="fps = 0.0: expected a positive number"):
        frame_periods(five, Path("m"), tmp_path / "ds")


def test_autoencoded_ends_are_the_last_frame_of_the_window_ending_at_the_horizon() -> None:
    from dreamx_phi_ros.evaluation.models import autoencoded_ends, vae_reconstruction
    from model.config import preset
    from model.predictor import Predictor

    predictor = Predictor.from_config(preset("tiny"), seed=0)
    T = predictor.max_frames
    H, W = predictor.image_size
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 256, (2, T + 6, H, W, 3), dtype=np.uint8)
    late = autoencoded_ends(predictor, frames, T + 6)
    assert late.shape == (2, H, W, 3)
    np.testing.assert_array_equal(late[1], vae_reconstruction(predictor, frames[1, 6:])[-1])
    early = autoencoded_ends(predictor, frames, 5)
    np.testing.assert_array_equal(early[0], vae_reconstruction(predictor, frames[0, :5])[-1])
    assert not np.array_equal(early[0], late[0])  # a different frame of the rollout


def test_eval_without_a_student_evaluates_the_shipped_model(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import dreamx_phi_ros.evaluation.command as evaluation
    from dreamx_phi_ros import shipped
    from dreamx_phi_ros.cli import main

    seen: list[tuple[Path, EvalConfig]] = []

    def record(student: Path, out: Path, config: EvalConfig, **_: object) -> dict[str, object]:
        seen.append((student, config))
        raise EvalError("stop here")  # what is checked is what evaluate() was given

    monkeypatch.setattr(evaluation, "evaluate", record)
    assert main(["eval", "--candidates", str(CANDIDATES), "--out", str(tmp_path / "e")]) == 2
    ((student, config),) = seen
    assert student == shipped.DEFAULT_MODEL
    assert config.camera == "angle"  # read from the shipped model's record
    monkeypatch.setattr(shipped, "DEFAULT_MODEL", tmp_path / "none")
    capsys.readouterr()
    assert main(["eval", "--candidates", str(CANDIDATES), "--out", str(tmp_path / "e")]) == 2
    assert "pass --student FOLDER" in capsys.readouterr().err


def test_eval_threads_sets_pytorchs_threads_and_rejects_a_negative_count(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    import dreamx_phi_ros.evaluation.command as evaluation
    from dreamx_phi_ros.cli import main

    threads: list[int] = []

    def record(*_: object, **__: object) -> dict[str, object]:
        threads.append(torch.get_num_threads())
        raise EvalError("stop here")

    monkeypatch.setattr(evaluation, "evaluate", record)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        args = ["eval", "--candidates", str(CANDIDATES), "--out", str(tmp_path / "e")]
        assert main([*args, "--threads", "1"]) == 2
        assert main(args) == 2  # 0, the default, leaves PyTorch's count as it is
        assert threads == [1, 1]
        torch.set_num_threads(2)
        assert main(args) == 2
        assert threads[-1] == 2
        capsys.readouterr()
        assert main([*args, "--threads", "-1"]) == 2
        assert "--threads -1: expected 0" in capsys.readouterr().err
        assert len(threads) == 3
    finally:
        torch.set_num_threads(before)


def test_eval_decoder_reaches_the_student_and_the_report_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import dreamx_phi_ros.evaluation.command as evaluation
    from dreamx_phi_ros.cli import main
    from dreamx_phi_ros.evaluation.report import markdown

    seen: list[str] = []

    def record(*_: object, decoder: str = "full", **__: object) -> dict[str, object]:
        seen.append(decoder)
        raise EvalError("stop here")

    monkeypatch.setattr(evaluation, "evaluate", record)
    args = ["eval", "--candidates", str(CANDIDATES), "--out", str(tmp_path / "e")]
    assert main([*args, "--decoder", "tiny"]) == 2
    assert main(args) == 2
    assert seen == ["tiny", "full"]
    assert "decode with the tiny decoder" in markdown({"student_decoder": "tiny"})
    assert "decoder" not in markdown({"student_decoder": "full"})
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    folder = save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    with pytest.raises(EvalError, match="no tiny decoder here"):
        evaluation.load_model(folder, "tiny")


def test_eval_refuses_a_candidate_set_given_twice(tmp_path: Path) -> None:
    from dreamx_phi_ros.evaluation.command import evaluate

    again = CANDIDATES.parent / ".." / CANDIDATES.parent.name / CANDIDATES.name  # same bag
    with pytest.raises(EvalError, match="given twice"):
        evaluate(tmp_path / "no-model", tmp_path / "out", EvalConfig(), teacher_path=None,
                 dataset=None, candidates=[CANDIDATES, again])
    assert not (tmp_path / "out").exists()


def test_ratio_interval_leaves_out_draws_without_pairs() -> None:
    low, high = ratio_interval([3.0, 0.0], [4.0, 0.0])  # the second set has no counted pair
    assert (low, high) == (0.75, 0.75)
    assert ratio_interval([0.0, 0.0], [0.0, 0.0]) is None


class _LastPoseOnly:
    """A model that is not causal in time: every frame shows the plan's last pose (x, left arm)."""

    max_frames = 5
    image_size = (8, 8)

    def predict_many(self, frame: np.ndarray, instruction: str, poses: np.ndarray,
                     grippers: np.ndarray, seed: int = 0, steps: int | None = None) -> np.ndarray:
        K, T = poses.shape[0], poses.shape[2]
        value = (poses[:, 0, -1, 0, 3] * 50).astype(np.uint8)
        return np.broadcast_to(value[:, None, None, None, None], (K, T, 8, 8, 3)).copy()


def test_a_choice_before_the_window_end_sees_no_pose_after_it() -> None:
    K, N = 2, 5
    frames = np.zeros((K, N, 8, 8, 3), np.uint8)
    frames[1, 3:] = 200  # the true futures part after frame 2
    poses = np.broadcast_to(np.eye(4), (K, 2, N, 4, 4)).copy()
    poses[1, 0, 3:, 0, 3] = 4.0  # the plans agree up to pose 2, then the second one moves
    cs = CandidateSet(name="s", frame=frames[0, 0], instruction="x", kinds=["nominal", "other"],
                      success=np.array([True, False]), poses=poses,
                      grippers=np.zeros((K, 2, N)), frames=frames)
    out = candidate_figures(_LastPoseOnly(), [cs], EvalConfig(choice_horizon=3, autoencoded=False),
                            show_progress=False)
    entry = out["sets"][0]
    assert entry["horizon"] == 3
    assert entry["scores"][0] == entry["scores"][1]  # one input up to the horizon: a tie
    assert entry["chosen"] == ["nominal", "other"]
    assert entry["same_plan_as_goal"] == ["nominal", "other"]


def _copy_without(src: Path, dst: Path, drop: str) -> Path:
    """A copy of the bag at ``src`` without the messages of topic ``drop``."""
    from rosbags.rosbag2 import Reader, Writer

    with Reader(src) as reader, Writer(dst, version=9) as writer:
        out = {}
        for conn in reader.connections:
            if conn.topic != drop:
                out[conn.id] = writer.add_connection(conn.topic, conn.msgtype,
                                                     typestore=None, msgdef=conn.msgdef.data,
                                                     rihs01=conn.digest)
        for conn, stamp, raw in reader.messages():
            if conn.id in out:
                writer.write(out[conn.id], stamp, raw)
    return dst


@pytest.mark.parametrize(("topic", "message"), [
    ("/candidates/c03/plan/left", r"candidate c03 has no /candidates/c03/\{plan/left\}"),
    ("/candidates/c03/angle/image/compressed", r"candidate c03 has no .*angle/image/compressed"),
])
def test_a_candidate_bag_missing_a_topic_is_named(tmp_path: Path, topic: str,
                                                  message: str) -> None:
    bag = _copy_without(CANDIDATES, tmp_path / "cut", topic)
    with pytest.raises(EvalError, match=message):
        read_candidate_set(bag, "angle")


def test_a_set_from_a_seed_outside_the_held_out_ones_is_warned_about(
        capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.evaluation.command import warn_not_held_out

    cs = read_candidate_set(CANDIDATES, "angle")
    assert cs.seed == 2
    warn_not_held_out(cs)
    assert "starts from seed 2, outside the held-out seeds 90000-99999" in capsys.readouterr().err
    warn_not_held_out(CandidateSet(name="h", frame=cs.frame, instruction="", kinds=cs.kinds,
                                   success=cs.success, poses=cs.poses, grippers=cs.grippers,
                                   frames=cs.frames, seed=90100))
    assert capsys.readouterr().err == ""


def test_a_failed_eval_leaves_no_partial_folder(tmp_path: Path) -> None:
    from dreamx_phi_ros.evaluation.command import evaluate
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text("{}")  # no fps: the run fails inside
    with pytest.raises(EvalError, match="fps"):
        evaluate(tmp_path / "tiny", tmp_path / "out", EvalConfig(), teacher_path=None,
                 dataset=tmp_path / "ds", candidates=[])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "tiny"]


def test_the_teacher_is_sampled_with_euler_steps_whatever_its_checkpoint_records(
        tmp_path: Path) -> None:
    from dreamx_phi_ros.evaluation.models import load_model, with_teacher_sampler
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    model = load_model(tmp_path / "tiny")
    assert model.config.sampler.kind == "student"
    assert with_teacher_sampler(model).config.sampler.kind == "teacher"


def test_clips_from_episodes_outside_the_held_out_seeds_are_warned_about(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.evaluation.command import warn_dataset_not_held_out

    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "conversion.json").write_text(json.dumps({
        "bags": [{"bag": "b/train", "custom_data": {"dreamx.seed": "10001"}},
                 {"bag": "b/held", "custom_data": {"dreamx.seed": "90002"}},
                 {"bag": "b/plain"}, {"bag": "b/odd", "custom_data": {"dreamx.seed": "--5"}},
                 {"bag": "b/list", "custom_data": ["dreamx.seed"]}],
        "episodes": [{"episode_index": 0, "bag": "b/train"}, {"episode_index": 1, "bag": "b/held"},
                     {"episode_index": 2, "bag": "b/plain"}, {"episode_index": 3, "bag": "b/odd"},
                     {"episode_index": 4, "bag": "b/list"}]}))
    warn_dataset_not_held_out(tmp_path / "ds", [1, 1])
    assert capsys.readouterr().err == ""
    warn_dataset_not_held_out(tmp_path / "ds", [0, 1, 2, 3, 4])
    err = capsys.readouterr().err
    assert ("clips from episodes 0 (seed 10001, a training seed), outside the held-out seeds "
            "90000-99999") in err
    assert "episodes 2, 3, 4 record no seed" in err  # none, not an integer, not a mapping
    # a dataset converted before the report held custom_data: the bag beside the dataset
    (tmp_path / "b" / "plain").mkdir(parents=True)
    (tmp_path / "b" / "plain" / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  custom_data:\n    dreamx.seed: '90001'\n")
    warn_dataset_not_held_out(tmp_path / "ds", [2])
    assert capsys.readouterr().err == ""


def test_earlier_results_stay_when_the_new_ones_cannot_take_their_place(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    from dreamx_phi_ros.evaluation import command
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    out = tmp_path / "e"
    config = EvalConfig(autoencoded=False)
    calls: list[int] = []  # the figures themselves are tested above; here, only the folder swap
    monkeypatch.setattr(command, "candidate_figures",
                        lambda *args: {"run": calls.append(1) or len(calls)})
    monkeypatch.setattr(command, "bars", lambda results: {})
    monkeypatch.setattr(command, "markdown", lambda results: f"run {results['candidates']}\n")
    command.evaluate(tmp_path / "tiny", out, config, teacher_path=None, dataset=None,
                     candidates=[CANDIDATES], show_progress=False)
    first = (out / "results.json").read_text()
    real = os.replace

    def refused(src: object, dst: object) -> None:
        if Path(str(dst)) == out:
            raise OSError("disk full")
        real(src, dst)  # type: ignore[arg-type]

    monkeypatch.setattr(command.os, "replace", refused)
    with pytest.raises(OSError, match="disk full"):
        command.evaluate(tmp_path / "tiny", out, config, teacher_path=None, dataset=None,
                         candidates=[CANDIDATES], show_progress=False)
    assert (out / "results.json").read_text() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e", "tiny"]  # nothing left beside
