"""`bench.train` prints the cache, teacher and distillation rates and refuses bad counts first."""

from __future__ import annotations

import pytest

from bench import train as train_bench


def test_train_bench_prints_the_three_rates_of_a_preset(
        capsys: pytest.CaptureFixture[str]) -> None:
    train_bench.main(["--presets", "tiny", "--steps", "1", "--clips", "2", "--batch-size", "1"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith(", 1 threads")
    assert "clips/s" in lines[1]
    assert lines[1].startswith("tiny: latent cache 2 clips")
    assert lines[2].startswith("tiny: teacher ")
    assert "steps/s (batch 1;" in lines[2]
    assert lines[3].startswith("tiny: distill ")
    assert "fake-score updates per step" in lines[3]


@pytest.mark.parametrize(("argv", "message"), [
    (["--steps", "0"], "argument --steps: 0: expected an int >= 1"),
    (["--clips", "0"], "argument --clips: 0: expected an int >= 1"),
    (["--batch-size", "-2"], "argument --batch-size: -2: expected an int >= 1"),
    (["--threads", "0"], "argument --threads: 0: expected an int >= 1"),
    (["--presets", "tiny", "bogus"], "--presets: unknown model preset 'bogus'"),
])
def test_train_bench_refuses_bad_arguments_before_any_run(
        argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        train_bench.main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
