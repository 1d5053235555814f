"""`bench.node` runs end to end on a short load: the overhead and load lines it prints.

A smoke test, not a timing: the figures are printed by the bench and read by people
(docs/budgets.md); here only that both runs complete and the node served what it was sent.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("options", [[], ["--jpeg", "--multi-threaded", "2"]],
                         ids=["single-raw", "multi-jpeg"])
def test_bench_node_runs_its_overhead_and_load(options: list[str]) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    result = subprocess.run(
        [sys.executable, "-m", "bench.node", "--plans", "5", "--seconds", "2", "--model-ms", "5",
         *options], capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    out = result.stdout
    overhead = re.search(r"overhead \((\d+) plans", out)
    assert overhead is not None, out
    assert overhead.group(1) == "5"
    load = re.search(r"(\d+) of (\d+) images, (\d+) plans sent, (\d+) served", out)
    assert load is not None, out
    images, sent_images, plans, served = (int(v) for v in load.groups())
    # a smoke test on a shared CPU: the node took images and served plans, none invented
    assert 0 < images <= sent_images
    assert 0 < served <= plans
    spun = "2-thread MultiThreadedExecutor" if options else "SingleThreadedExecutor"
    assert spun in out
    assert ("jpeg camera" in out) == bool(options)


def test_bench_node_refuses_an_overhead_run_of_no_plans() -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    result = subprocess.run([sys.executable, "-m", "bench.node", "--plans", "0"],
                            capture_output=True, text=True, timeout=60, env=env, cwd=ROOT)
    assert result.returncode == 2  # refused before any node starts: no percentile of nothing
    assert "--plans 0: expected an int >= 1" in result.stderr


@pytest.mark.parametrize(("argv", "message"), [
    (["--seconds", "0"], "--seconds 0.0: expected a load run > 0 s (or --overhead-only)"),
    (["--frames", "1"], "--frames 1: expected a plan horizon >= 2"),
    (["--model-ms", "-5"], "--model-ms -5, --size 96 128: expected a latency >= 0"),
    (["--size", "0", "0"], "--model-ms 50, --size 0 0: expected a latency >= 0"),
    (["--checkpoint", "missing_model"], "--checkpoint missing_model: no such file or folder"),
])
def test_bench_node_refuses_bad_arguments_before_any_node_starts(
        argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    from bench import node

    with pytest.raises(SystemExit) as exit_:
        node.main(argv)  # --size 0 0 waited 30 s for a rollout, then aborted
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_bench_node_feeder_refuses_a_run_of_no_time(capsys: pytest.CaptureFixture[str]) -> None:
    from bench import node_feeder

    with pytest.raises(SystemExit) as exit_:
        node_feeder.main(["--seconds", "0"])
    assert exit_.value.code == 2
    assert "--seconds 0.0, --wait 30.0: expected a run > 0 s" in capsys.readouterr().err
