"""`bench.model` with the teacher skipped prints no NaN row; `bench.train_fsdp --help` runs nothing."""

from __future__ import annotations

import math

import pytest

from bench import model as model_bench
from bench import train_fsdp

# the bench's instruction is longer than the tiny preset's text encoder takes: said, and meant
pytestmark = pytest.mark.filterwarnings("ignore:instruction .* tokens:UserWarning")


def test_model_bench_without_the_teacher_prints_no_teacher_row(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert model_bench.main(["--presets", "tiny", "--repeats", "1", "--threads", "1",
                             "--teacher-steps", "0"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("[tiny] K=")]
    assert len(rows) == 6  # forward, decode and the 4-step rollout, for K = 1 and 8
    assert "nan" not in out
    assert "teacher" not in out
    times = [float(line.split(" ms")[0].split()[-1]) for line in rows]
    assert all(math.isfinite(t) and t > 0 for t in times)


def test_model_bench_teacher_row_names_its_steps(capsys: pytest.CaptureFixture[str]) -> None:
    assert model_bench.main(["--presets", "tiny", "--repeats", "1", "--threads", "1",
                             "--teacher-steps", "2"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if "(teacher" in line]
    assert [r.split(":")[1].split()[0] for r in rows] == ["2-step", "2-step"]


def test_train_fsdp_help_starts_no_torchrun(monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    def refuse(*_: object, **__: object) -> None:
        raise AssertionError("--help started the FSDP run")

    monkeypatch.setattr(train_fsdp.subprocess, "run", refuse)
    with pytest.raises(SystemExit) as exit_:
        train_fsdp.main(["--help"])
    assert exit_.value.code == 0
    assert "FSDP against DDP" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "message"), [
    (["--repeats", "0"], "argument --repeats: 0: expected an int >= 1"),
    (["--threads", "0"], "argument --threads: 0: expected an int >= 1"),
    (["--teacher-steps", "-1"], "--teacher-steps -1: expected an int >= 0"),
    (["--presets", "tiny", "bogus"], "--presets: unknown model preset 'bogus'"),
])
def test_model_bench_refuses_bad_arguments_before_timing(
        argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        model_bench.main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
