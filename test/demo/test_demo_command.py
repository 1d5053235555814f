"""`dreamx-phi demo`: offline on the sample bag, and live (simulator + predictor on one graph)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dreamx_phi_ros.cli import main


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    path = tmp_path_factory.mktemp("tiny") / "checkpoint"
    save_checkpoint(path, build_model(preset("tiny"), seed=0))
    return path


def test_demo_without_a_model_says_what_to_pass(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros import shipped

    monkeypatch.setattr(shipped, "DEFAULT_MODEL", tmp_path / "no_default_model")
    assert main(["demo", "--out", str(tmp_path / "o")]) == 2
    assert "pass --checkpoint FOLDER" in capsys.readouterr().err


def test_demo_scores_the_sample_bag(checkpoint: Path, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o")]) == 0
    assert capsys.readouterr().out.strip().endswith(f"report: {tmp_path / 'o' / 'index.html'}")


@pytest.mark.slow
def test_demo_live_serves_the_simulator_plans(checkpoint: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("mujoco")
    out = tmp_path / "live"
    assert main(["demo", "--live", "--checkpoint", str(checkpoint), "--seconds", "8",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["diagnostics"]["rollouts_served"] > 0
    assert summary["diagnostics"]["plans_dropped_invalid"] == 0
    assert (out / "last_rollout.png").is_file()
    assert "rollouts served" in capsys.readouterr().out


def test_live_summary_accounts_for_every_plan_received(tmp_path: Path) -> None:
    from dreamx_phi_ros.demo import live_summary

    values = {"plans_received": 98, "rollouts_served": 9, "latency_p50_ms": "7602.53",
              "plans_dropped_stale": 21, "plans_dropped_overflow": 36, "plans_dropped_partial": 0,
              "plans_dropped_invalid": 0, "plans_dropped_no_image": 0, "queued_plans": 32}
    line = live_summary(10.0, values, tmp_path)
    assert line == (f"live for 10 s: 98 plans received, 9 rollouts served (latency p50 7602.53 "
                    f"ms), dropped: stale 21, overflow 36, partial 0, invalid 0, no_image 0; "
                    f"still queued at the end 32; output: {tmp_path}")
