"""bench.vae_width runs and prints one line per width (on the tiny preset, seconds)."""

from __future__ import annotations

import pytest

from bench import vae_width


def test_vae_width_prints_each_width(capsys: pytest.CaptureFixture[str]) -> None:
    assert vae_width.main(["--preset", "tiny", "--widths", "4", "8", "--steps", "1",
                           "--batch-size", "1", "--threads", "1"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("base width")]
    assert [ln.split(":")[0] for ln in lines] == ["base width   4", "base width   8"]
    params = [int(ln.split(":")[1].split("parameters")[0].replace(",", "")) for ln in lines]
    assert params[1] > params[0]  # the wider autoencoder has more parameters


def test_vae_width_refuses_a_zero_width() -> None:
    with pytest.raises(SystemExit):
        vae_width.main(["--preset", "tiny", "--widths", "0"])


@pytest.mark.parametrize(("argv", "message"), [
    (["--threads", "0"], "argument --threads: 0: expected an int >= 1"),
    (["--object-weight", "-1"], "--object-weight -1.0: expected a number >= 0"),
    (["--preset", "bogus"], "--preset: unknown model preset 'bogus'"),
])
def test_vae_width_refuses_bad_arguments(argv: list[str], message: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        vae_width.main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
