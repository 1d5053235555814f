"""`bench.sim` refuses a bad count or frame size by name before it renders anything."""

from __future__ import annotations

import pytest

from bench import sim as sim_bench


@pytest.mark.parametrize(("argv", "message"), [
    (["--episodes", "0"], "--episodes and --record-every: expected ints >= 1"),
    (["--record-every", "0"], "--episodes and --record-every: expected ints >= 1"),
    (["--height", "-1"], "--height, --width: height=-1 is not valid; expected an int in [16, 2048]"),
    (["--width", "5000"], "--height, --width: width=5000 is not valid"),
])
def test_sim_bench_refuses_bad_arguments(argv: list[str], message: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        sim_bench.main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
