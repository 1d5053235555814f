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
