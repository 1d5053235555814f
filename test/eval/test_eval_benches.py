"""The plan-choice benches: the autoencoder's ceiling, the fate-region difference, the margins."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench import choice_ceiling, fate_difference

CANDIDATES = Path(__file__).resolve().parents[2] / "bags" / "transfer_cube_clean_seed0002_candidates"


def test_fate_region_and_its_differences_against_hand_values() -> None:
    a = np.zeros((4, 5, 3), np.uint8)
    b = a.copy()
    b[1, 2] = (30, 30, 30)  # 90 summed: in the region at 60
    b[3, 4] = (10, 10, 10)  # 30 summed: not
    region = fate_difference.fate_region(a, b, 60.0)
    assert region.sum() == 1
    assert region[1, 2]
    inside, outside = fate_difference.region_difference(a, b, region)
    assert inside == pytest.approx(90.0)
    assert outside == pytest.approx(30.0 / 19)


def test_benches_run_on_the_sample_candidate_set(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    args = ["--model", str(tmp_path / "tiny"), "--candidates", str(CANDIDATES)]
    assert choice_ceiling.main(args) == 0
    out = capsys.readouterr().out
    assert "plan choice,   true: 100.0 %" in out  # the true futures rank the goal's own plan first
    assert "VAE-drawn" in out
    assert fate_difference.main([*args, "--frames", "16", "32"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()
            if line.split()[:1] in (["16"], ["32"])]
    assert rows
    # a fresh model's action branch is zero-initialised (eq. 3-4): every plan gets one prediction
    assert all(float(r[8]) == 0.0 for r in rows)  # columns: ... vae / out, pred / out, ratio


def test_fate_fit_pairs_each_start_with_its_scripted_clip() -> None:
    from bench.fate_fit import paired_starts

    seed = "data/b/transfer_cube_clean_seed10800"
    sources = [(f"{seed}_scripted", 0.0, 0), (f"{seed}_scripted", 0.0, 8),
               (f"{seed}_early_close", 0.0, 0), (f"{seed}_early_close", 0.0, 8),
               (f"{seed}_late_close", 0.0, 4),  # off the every-8 grid
               ("data/b/insertion_clean_seed10801_early_close", 0.0, 8),  # no scripted partner
               ("data/b/recorded_on_a_robot", 0.0, 8), None]
    found = paired_starts(sources, 8, (0, None), ["early_close", "late_close"])
    assert found == {f"{seed[7:]}@0.000@0": {"scripted": 0, "early_close": 2},
                     f"{seed[7:]}@0.000@8": {"scripted": 1, "early_close": 3}}
    assert list(paired_starts(sources, 8, (4, 8), ["early_close"])) == [f"{seed[7:]}@0.000@8"]
    assert paired_starts(sources, 4, (0, None), ["late_close"]) == {}  # its start has no scripted


def test_plan_denoise_pools_the_region_and_projects_on_the_true_difference() -> None:
    import torch

    from bench.plan_denoise import along, latent_region

    region = np.zeros((16, 24), bool)
    region[9, 17] = True  # one pixel: latent token (1, 2) of an 8x8 grid
    tokens = latent_region(region, (2, 3))
    assert tokens.tolist() == [[False, False, False], [False, False, True]]
    with pytest.raises(ValueError, match="does not tile"):
        latent_region(np.zeros((15, 24), bool), (2, 3))
    truth = torch.tensor([2.0, 0.0, -1.0])
    assert along(truth, truth) == pytest.approx(1.0)
    assert along(0.5 * truth + torch.tensor([0.0, 3.0, 0.0]), truth) == pytest.approx(0.5)
    assert along(-truth, truth) == pytest.approx(-1.0)
    assert np.isnan(along(truth, torch.zeros(3)))


def _set(name: str, kinds: list[str], success: list[bool], scores: list[float],
         goal: str = "nominal") -> dict[str, object]:
    return {"set": name, "kinds": kinds, "success": success, "goal": goal, "scores": scores}


def test_choice_margins_counts_the_sets_where_a_failing_plan_beats_the_goals() -> None:
    from bench.choice_margins import margins

    kinds = ["nominal", "late_close", "high_meet"]
    results = {"candidates": {"sets": [
        _set("a", kinds, [True, False, True], [22.60, 22.65, 17.0]),  # late_close by 0.05
        _set("b", kinds, [True, False, True], [23.0, 21.0, 23.0]),  # a tie of two successes
        {"set": "c", "kinds": kinds, "success": [False] * 3},  # no success: not counted
    ]}}
    m = margins(results, tie_db=0.1)
    assert m.sets == 2
    assert m.first == {"late_close": 1.0, "nominal": 0.5, "high_meet": 0.5}
    assert m.goal_beaten == 1
    assert m.beaten_by == {"late_close": 1}
    assert m.margins_db == pytest.approx((0.05,))
    assert m.near_ties == 2  # 0.05 dB apart in a, equal in b
    assert margins(results, tie_db=0.01).near_ties == 1
    assert m.chosen == (0.0, 1.0)  # a: late_close fails; b: two tied successes
    assert m.odds == pytest.approx((2 / 3, 2 / 3))


def test_choice_margins_names_a_file_that_is_not_eval_results(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from bench.choice_margins import main

    good = tmp_path / "results.json"
    good.write_text(json.dumps({"candidates": {"sets": [
        _set("a", ["nominal", "early_close"], [True, False], [20.0, 20.3])]}}))
    assert main([str(good)]) == 0
    out = capsys.readouterr().out
    assert "1 of 1 sets" in out
    assert "early_close 1" in out
    assert "0.300 to 0.300 dB" in out
    assert "plan choice: 0.0 % vs 50.0 % random, 0.00x" in out  # one set: no interval
    assert "bootstrap" not in out
    bad = tmp_path / "other.json"
    bad.write_text(json.dumps({"frame_quality": {}}))
    with pytest.raises(SystemExit):
        main([str(bad)])
    assert "other.json" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"candidates": {"sets": [
        _set("z", ["nominal"], [True], [1.0, 2.0])]}}))
    with pytest.raises(SystemExit):
        main([str(broken)])
    assert "1 kinds, 2 scores" in capsys.readouterr().err


def test_choice_rules_rank_the_goal_itself_first_under_every_rule() -> None:
    from bench.choice_rules import RULES, rule_scores

    rng = np.random.default_rng(0)
    goal = rng.integers(0, 256, (16, 20, 3), dtype=np.uint8)
    near = np.clip(goal.astype(int) + 20, 0, 255).astype(np.uint8)
    far = 255 - goal
    # three candidates, five frames each: their last frame is goal, near and far
    ends = np.stack([goal, near, far])
    pred = {s: np.repeat(ends[:, None], 5, axis=1) for s in (0, 7)}

    def latents(frames: np.ndarray) -> np.ndarray:  # a stand-in encoder: the pixels themselves
        return frames.reshape(len(frames), -1).astype(np.float64)

    observation = np.zeros_like(goal)
    scores = rule_scores(pred, goal, observation, 3, latents)
    assert set(scores) == set(RULES)
    for rule in RULES:
        assert scores[rule][0] > scores[rule][1] > scores[rule][2], rule
    assert scores["psnr_end"][0] == pytest.approx(100.0)  # psnr()'s cap for identical frames


def test_choice_rules_bench_runs_on_the_sample_candidate_set(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bench import choice_rules
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    assert choice_rules.main(["--model", str(tmp_path / "tiny"), "--candidates", str(CANDIDATES),
                              "--seeds", "0", "3"]) == 0
    out = capsys.readouterr().out
    assert "1 sets, seeds [0, 3]" in out
    for rule in ("random", *choice_rules.RULES):
        assert f"{rule:>15}: " in out
    with pytest.raises(SystemExit):
        choice_rules.main(["--model", str(tmp_path / "tiny"), "--candidates", str(CANDIDATES),
                           "--seeds", "0", "0"])


def test_change_region_is_where_the_goal_left_the_observation() -> None:
    from bench.choice_rules import change_region, region_psnr

    observation = np.zeros((10, 10, 3), np.uint8)
    goal = observation.copy()
    goal[5, 5] = (30, 30, 30)  # 90 summed: changed
    goal[0, 0] = (10, 10, 10)  # 30 summed: not
    region = change_region(observation, goal)
    assert region.sum() == 25  # one pixel grown by 2
    assert region[3:8, 3:8].all()
    assert change_region(observation, observation).all()  # nothing changed: the whole frame
    assert region_psnr(goal, goal, region) == pytest.approx(100.0)
    assert region_psnr(observation, goal, region) == pytest.approx(
        10 * np.log10(255.0 ** 2 / (30.0 ** 2 / 25)))


def _scored(name: str, success: list[bool], scores: list[float],
            wins: list[bool]) -> dict[str, object]:
    kinds = ["nominal", "wrong_arm", "stop_short"][:len(success)]
    entry = _set(name, kinds, success, scores)
    if not any(success):  # as the evaluation writes it: no goal, so no scores
        del entry["scores"], entry["goal"]
    entry["pairs"] = [{"i": kinds[k % len(kinds)], "j": "x", "own_psnr": 20.0 + win,
                       "other_psnr": 20.5} for k, win in enumerate(wins)]
    return entry


def test_pool_eval_adds_disjoint_sets_and_refuses_a_set_twice(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from bench.pool_eval import main, pool, scene, tally

    assert scene("insertion_randomised_seed90300_candidates") == "insertion_randomised"
    assert scene("a1") == "a1"  # not named by `sim candidates`: the set is its own scene

    a = {"student": "m", "candidates": {"sets": [
        _scored("a1", [True, False], [22.0, 21.0], [True, True]),
        _scored("a2", [False, False], [22.0, 21.0], [True, False])]}}  # no success: no choice
    b = {"student": "m", "candidates": {"sets": [
        _scored("b1", [True, False, False], [20.0, 21.0, 19.0], [True, False, False, True])]}}
    ta, tb = tally(a), tally(b)
    assert ta.faithful == (2.0, 1.0)
    assert ta.pairs == (2.0, 2.0)
    assert ta.chosen == (1.0,)
    assert ta.odds == (0.5,)
    both = pool([ta, tb])
    assert sum(both.faithful) / sum(both.pairs) == 5 / 8
    assert both.by_kind == {"nominal": (4, 4), "wrong_arm": (1, 3), "stop_short": (0, 1)}
    assert both.by_scene == {"a1": (2, 2), "a2": (1, 2), "b1": (2, 4)}
    assert both.chosen == (1.0, 0.0)
    assert both.odds == pytest.approx((0.5, 1 / 3))
    with pytest.raises(ValueError, match="'a1' is in two evaluations"):
        pool([ta, ta])
    doubled = {"candidates": {"sets": a["candidates"]["sets"] * 2}}
    with pytest.raises(ValueError, match="'a1' was evaluated twice in one results.json"):
        tally(doubled)
    files = []
    for name, results in (("a", a), ("b", b)):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(results))
        files.append(str(path))
    assert main([*files, "--by-kind", "--by-scene"]) == 0
    out = capsys.readouterr().out
    assert "pooled: 3 sets, 2 with a success" in out
    assert "faithfulness: 62.50 % (5/8 pairs) (95 % bootstrap interval" in out
    assert "predicting wrong_arm: 33.3 % (1/3)" in out
    assert "in b1 sets: 50.0 % (2/4)" in out
    assert "plan choice: 50.0 % vs 41.7 % random, 1.20x" in out
    other = tmp_path / "other_model.json"
    other.write_text(json.dumps({**b, "student": "n"}))
    with pytest.raises(SystemExit):
        main([files[0], str(other)])
    assert "different models" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([files[0], files[0]])
    assert "two evaluations" in capsys.readouterr().err
    seeded = tmp_path / "seed1.json"
    seeded.write_text(json.dumps({**b, "config": {"seed": 1}}))
    with pytest.raises(SystemExit):
        main([files[0], str(seeded)])
    err = capsys.readouterr().err
    assert "different settings" in err
    assert "'seed': '1'" in err
