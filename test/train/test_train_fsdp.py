"""FSDP2 sharding of the teacher stage: the same weights as DDP, exact resume, config rules."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from model.train_errors import TrainingConfigError
from model.trainer import recipe

STEP4 = "checkpoints/step-0000004"
FILES = (f"{STEP4}/weights.safetensors", f"{STEP4}/ema.safetensors",
         f"{STEP4}/optim.safetensors", "model/transformer.safetensors")


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a if a[k].numel())


def test_parallel_field_defaults_and_validation() -> None:
    assert recipe("teacher", "tiny").parallel == "ddp"
    assert recipe("teacher", "sim-small").parallel == "ddp"
    assert recipe("teacher", "wan2.2-ti2v-5b").parallel == "fsdp"
    assert recipe("distill", "wan2.2-ti2v-5b").parallel == "ddp"
    assert recipe("teacher", "tiny", parallel="fsdp").to_dict()["parallel"] == "fsdp"
    with pytest.raises(TrainingConfigError, match=r"TrainConfig\.parallel = 'zero'"):
        recipe("teacher", "tiny", parallel="zero")
    with pytest.raises(TrainingConfigError, match=r"parallel = 'fsdp' with stage 'distill'"):
        recipe("distill", "tiny", parallel="fsdp")


@pytest.mark.slow
def test_fsdp_matches_ddp_and_resumes_exactly(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    torchrun = Path(sys.executable).with_name("torchrun")
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [str(torchrun), "--nproc_per_node", "2", "--master_port", str(29100 + os.getpid() % 400),
         str(root / "test" / "train" / "fsdp_driver.py"), str(tmp_path)],
        env=env, cwd=root, capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    losses = json.loads((tmp_path / "losses.json").read_text())
    assert losses["fsdp"] == pytest.approx(losses["ddp"], rel=1e-5)
    assert losses["resume"] == losses["fsdp"]
    assert len(losses["cross"]) == 2
    # Training moved the weights far more than the two layouts disagree.
    moved = _max_diff(load_file(str(tmp_path / "fsdp" / "checkpoints/step-0000002/weights.safetensors")),
                      load_file(str(tmp_path / "fsdp" / FILES[0])))
    assert moved > 1e-3
    for name in FILES:
        ddp = load_file(str(tmp_path / "ddp" / name))
        fsdp = load_file(str(tmp_path / "fsdp" / name))
        assert any(k.startswith("net.transformer.blocks.") for k in ddp) or "weights" not in name
        assert _max_diff(ddp, fsdp) < 1e-5, name
        resumed = load_file(str(tmp_path / "resume" / name))
        for k in fsdp:
            assert torch.equal(fsdp[k], resumed[k]), (name, k)
        cross = load_file(str(tmp_path / "cross" / name))
        assert _max_diff(ddp, cross) < 1e-5, name


def test_cli_passes_parallel_to_the_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    assert main(["train", "distill", "--dataset", "synthetic:2", "--config", "tiny",
                 "--out", str(tmp_path / "o"), "--parallel", "fsdp", "--no-progress"]) == 2
    assert "parallel = 'fsdp' with stage 'distill'" in capsys.readouterr().err
