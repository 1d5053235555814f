"""The round script: valid bash, prints its usage, refuses to run without the package's CLI."""

from __future__ import annotations

import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "round_angle_close.sh"


def test_round_script_parses_and_prints_its_usage() -> None:
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
    done = subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stdout.startswith("One whole round of the default model")
    assert "TEACHER_STEPS" in done.stdout
    assert "GRIPPER_TOKENS" in done.stdout
    assert "MIX_CAMERA" in done.stdout
    assert "set -e" not in done.stdout  # the usage is the header, not the code


def test_round_script_names_a_missing_cli(tmp_path: Path) -> None:
    done = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "work")], capture_output=True,
                          text=True, env={"PATH": "/usr/bin:/bin", "DX": str(tmp_path / "none")})
    assert done.returncode == 2
    assert f"{tmp_path / 'none'} not found" in done.stderr
    assert not (tmp_path / "work").exists()  # nothing was started
