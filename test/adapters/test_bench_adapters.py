"""`bench.adapters` says how many runs each of its rows is the median of."""

from __future__ import annotations

import pytest

from bench import adapters


def test_adapters_bench_names_the_runs_of_the_codec_rows(
        capsys: pytest.CaptureFixture[str]) -> None:
    adapters.main(["--repeat", "3"])
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("480x640 rgb8 frames; 3 runs each (20 for jpeg and png)")
    assert len([line for line in out[1:] if " / " in line]) == 8  # the conversions timed
    assert out[-1].endswith("(no copy): True")


@pytest.mark.parametrize("repeat", ["0", "-5"])
def test_adapters_bench_refuses_no_runs(repeat: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        adapters.main(["--repeat", repeat])
    assert exit_.value.code == 2  # not a median of no samples after the header
    assert f"argument --repeat: {repeat}: expected an int >= 1" in capsys.readouterr().err
