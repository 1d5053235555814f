"""`bench.conv` alternates two kernels on one rollout and refuses bad counts before timing."""

from __future__ import annotations

import pytest

from bench import conv
from model.onednn import onednn_available

# the bench's instruction is longer than the tiny preset's text encoder takes: said, and meant
pytestmark = pytest.mark.filterwarnings("ignore:instruction .* tokens:UserWarning")


@pytest.mark.skipif(not onednn_available(), reason="this PyTorch build has no oneDNN")
@pytest.mark.parametrize("kernel", ["conv", "norm"])
def test_conv_bench_prints_both_kernels_for_one_and_eight_plans(
        kernel: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert conv.main(["--kernel", kernel, "--preset", "tiny", "--repeats", "1",
                      "--repeats-many", "1", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert [line.split(":")[0] for line in out.splitlines() if "largest pixel difference" in line] \
        == ["K=1", "K=8"]
    assert out.count(" ms  [") == 4  # each kernel's median and times, for K = 1 and 8


@pytest.mark.parametrize(("argv", "message"), [
    (["--repeats", "0"], "argument --repeats: 0: expected an int >= 1"),
    (["--repeats-many", "-1"], "argument --repeats-many: -1: expected an int >= 1"),
    (["--threads", "0"], "argument --threads: 0: expected an int >= 1"),
    (["--preset", "bogus"], "--preset: unknown model preset 'bogus'"),
])
def test_conv_bench_refuses_bad_arguments(argv: list[str], message: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        conv.main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
