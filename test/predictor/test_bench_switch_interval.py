"""`bench.switch_interval` prints each interval's median and refuses what would time nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import switch_interval

pytestmark = pytest.mark.filterwarnings("ignore:instruction .* tokens:UserWarning")


def test_switch_interval_prints_one_median_per_interval_and_repeat(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    switch_interval.main(["--checkpoint", str(tmp_path / "tiny"), "--repeats", "1",
                          "--rollouts", "1", "--intervals-ms", "5", "0.25"])
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == ["switch interval 5 ms",
                                                      "switch interval 0.25 ms"]
    assert all(line.endswith("ms (1 rollouts)") and "nan" not in line for line in lines)


@pytest.mark.parametrize(("argv", "message"), [
    (["--rate", "0"], "--rate 0.0, --busy-ms 3.0: expected a rate > 0"),
    (["--busy-ms", "-1"], "--busy-ms -1.0: expected a rate > 0 and a busy time >= 0"),
    (["--intervals-ms", "0", "5"], "--intervals-ms [0.0, 5.0]: expected two intervals > 0"),
    (["--rollouts", "0"], "argument --rollouts: 0: expected an int >= 1"),
    (["--repeats", "0"], "argument --repeats: 0: expected an int >= 1"),
    (["--threads", "0"], "argument --threads: 0: expected an int >= 1"),
    (["--checkpoint", "missing_model"], "--checkpoint missing_model: no such file or folder"),
])
def test_switch_interval_refuses_bad_arguments(argv: list[str], message: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        switch_interval.main(["--checkpoint", str(Path(__file__).parents[2] / "bags"), *argv])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
