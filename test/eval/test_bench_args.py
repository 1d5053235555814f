"""The model benches refuse a bad count or a missing path by name, before any model loads."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MODEL = str(ROOT / "dreamx_phi_ros" / "default_model")
CANDIDATES = str(ROOT / "bags" / "transfer_cube_clean_seed0002_candidates")
ON_CANDIDATES = ["--model", MODEL, "--candidates", CANDIDATES]
ON_DATASET = ["--model", MODEL, "--dataset", str(ROOT)]  # a folder that exists

BENCHES = {
    "choice_ceiling": ON_CANDIDATES, "choice_rules": ON_CANDIDATES,
    "fate_difference": ON_CANDIDATES, "gripper_effect": ON_CANDIDATES,
    "object_following": ON_CANDIDATES, "plan_following": ON_CANDIDATES,
    "fate_fit": ON_DATASET, "plan_denoise": ON_DATASET, "vae_recon": ON_DATASET,
}


def _refused(name: str, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    bench = importlib.import_module(f"bench.{name}")
    with pytest.raises(SystemExit) as exit_:
        bench.main(argv)
    assert exit_.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(BENCHES))
def test_no_threads_is_refused_by_name(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(name, [*BENCHES[name], "--threads", "0"], capsys)
    assert "argument --threads: 0: expected an int >= 1" in err


@pytest.mark.parametrize("name", sorted(BENCHES))
def test_a_missing_model_is_refused_by_name(name: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    argv = list(BENCHES[name])
    argv[1] = str(tmp_path / "missing")
    err = _refused(name, argv, capsys)
    assert f"--model {tmp_path / 'missing'}: no such file or folder" in err


@pytest.mark.parametrize("name", sorted(n for n, a in BENCHES.items() if a is ON_CANDIDATES))
def test_a_missing_candidate_set_is_refused_before_the_first_set_runs(
        name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(name, [*ON_CANDIDATES, str(tmp_path / "typo")], capsys)
    assert f"--candidates {tmp_path / 'typo'}: no such file or folder" in err


@pytest.mark.parametrize("name", ["fate_fit", "plan_denoise"])
def test_a_folder_that_is_no_dataset_is_refused_by_name(
        name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(name, ["--model", MODEL, "--dataset", str(tmp_path)], capsys)
    assert f"{tmp_path}: no meta/info.json" in err


def test_vae_recon_refuses_no_clips_and_missing_weights(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "argument --clips: 0: expected an int >= 1" in _refused(
        "vae_recon", [*ON_DATASET, "--clips", "0"], capsys)
    assert f"--weights {tmp_path / 'ema.safetensors'}: no such file" in _refused(
        "vae_recon", [*ON_DATASET, "--weights", str(tmp_path / "ema.safetensors")], capsys)


def test_object_following_refuses_an_object_of_no_pixels(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert "argument --min-px: 0: expected an int >= 1" in _refused(
        "object_following", [*ON_CANDIDATES, "--min-px", "0"], capsys)


@pytest.mark.parametrize("name", ["gripper_effect", "object_following"])
def test_no_sampling_steps_are_refused_by_name(name: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(name, [*ON_CANDIDATES, "--steps", "0"], capsys)
    assert "argument --steps: 0: expected an int >= 1" in err  # not after the model loaded


def test_the_results_benches_refuse_a_missing_file_and_a_negative_tie(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = str(ROOT / "dreamx_phi_ros" / "default_model" / "results.json")
    assert "--tie-db -1.0: expected a number >= 0" in _refused(
        "choice_margins", [results, "--tie-db", "-1"], capsys)
    for name in ("choice_margins", "pool_eval"):
        assert f"{tmp_path / 'results.json'}: [Errno 2]" in _refused(
            name, [str(tmp_path / "results.json")], capsys)
