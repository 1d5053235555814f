"""`ros2 run dreamx_phi_ros <exe>` works after a plain `pip install .` (no colcon).

ros2cli resolves an executable as ``get_package_prefix(pkg) / "lib" / pkg / exe`` and requires it
to be executable (ros2run.api.get_executable_path). This test installs the package from the
source tree into a fresh prefix with pip, points AMENT_PREFIX_PATH at it, and repeats that lookup.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGE = "dreamx_phi_ros"


def _installed_here() -> str | None:
    """The RECORD of this environment's installation of the package, if it has one (looked up
    in its site-packages: the source tree's egg-info would answer importlib.metadata first)."""
    records = sorted(Path(sysconfig.get_path("purelib")).glob(f"{PACKAGE}-*.dist-info/RECORD"))
    return records[-1].read_text(encoding="utf-8") if records else None


BEFORE: dict[str, str | None] = {}


@pytest.fixture(scope="module")
def pip_prefix(tmp_path_factory: pytest.TempPathFactory) -> Path:
    prefix = tmp_path_factory.mktemp("prefix")
    build = tmp_path_factory.mktemp("build")
    BEFORE["record"] = _installed_here()
    # --ignore-installed: without it pip first uninstalls the copy in the running environment
    # (the venv's console script and launchers), since it is "already installed".
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--ignore-installed", "--prefix", str(prefix), str(REPO)],
        check=True, cwd=build, env={**os.environ, "PIP_NO_WARN_SCRIPT_LOCATION": "1"},
    )
    return prefix


def test_installing_into_a_prefix_leaves_this_environment_alone(pip_prefix: Path) -> None:
    if BEFORE["record"] is None:
        pytest.skip("the package is not installed in this environment (tests run from source)")
    assert _installed_here() == BEFORE["record"]


def _env(prefix: Path) -> dict[str, str]:
    purelib = sysconfig.get_path("purelib", vars={"base": str(prefix), "platbase": str(prefix)})
    return {
        **os.environ,
        "AMENT_PREFIX_PATH": str(prefix),
        "PYTHONPATH": purelib,  # the prefix is not a venv: tell python3 where the package went
        "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]),
    }


def _lookup(prefix: Path) -> str:
    code = f"from ament_index_python import get_package_prefix; print(get_package_prefix({PACKAGE!r}))"
    done = subprocess.run([sys.executable, "-c", code], env=_env(prefix), capture_output=True,
                          text=True, check=True)
    return done.stdout.strip()


def test_ament_index_resolves_the_pip_prefix(pip_prefix: Path) -> None:
    assert Path(_lookup(pip_prefix)) == pip_prefix
    assert (pip_prefix / "share" / PACKAGE / "package.xml").is_file()


def test_sample_bags_are_installed_under_share(pip_prefix: Path) -> None:
    bags = sorted(p.name for p in (REPO / "bags").iterdir() if p.is_dir())
    assert bags
    for name in bags:
        for source in (REPO / "bags" / name).iterdir():
            installed = pip_prefix / "share" / PACKAGE / "bags" / name / source.name
            assert installed.read_bytes() == source.read_bytes(), installed


def test_launch_files_and_parameters_are_installed_under_share(pip_prefix: Path) -> None:
    share = pip_prefix / "share" / PACKAGE
    for folder, pattern in (("launch", "*.launch.py"), ("config", "*.yaml")):
        shipped = sorted((REPO / folder).glob(pattern))
        assert shipped
        for source in shipped:
            assert (share / folder / source.name).read_bytes() == source.read_bytes()


def test_every_executable_answers_help(pip_prefix: Path) -> None:
    lib = Path(_lookup(pip_prefix)) / "lib" / PACKAGE
    executables = sorted(p for p in lib.iterdir() if p.is_file())
    shipped = sorted(p.name for p in (REPO / "launchers").iterdir())
    assert [p.name for p in executables] == shipped
    for exe in executables:
        assert os.access(exe, os.X_OK), f"{exe} is not executable"
        done = subprocess.run([str(exe), "--help"], env=_env(pip_prefix), capture_output=True,
                              text=True, timeout=120, check=False)
        assert done.returncode == 0, f"{exe.name} --help failed:\n{done.stderr}"
        assert "usage:" in done.stdout


def test_console_script_is_installed(pip_prefix: Path) -> None:
    done = subprocess.run([str(pip_prefix / "bin" / "dreamx-phi"), "--help"], env=_env(pip_prefix),
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert "selfcheck" in done.stdout


def test_a_source_tree_in_the_current_folder_does_not_shadow_the_install(
        pip_prefix: Path, tmp_path: Path) -> None:
    """`ros2 run` from a checkout's root must run the installed package, not the folder's."""
    shadow = tmp_path / PACKAGE
    shadow.mkdir()
    (shadow / "__init__.py").write_text("raise SystemExit('imported the shadowing copy')\n")
    lib = Path(_lookup(pip_prefix)) / "lib" / PACKAGE
    for exe in sorted(p for p in lib.iterdir() if p.is_file()):
        done = subprocess.run([str(exe), "--help"], cwd=tmp_path, env=_env(pip_prefix),
                              capture_output=True, text=True, timeout=120, check=False)
        assert done.returncode == 0, f"{exe.name}: {done.stderr}"
        assert "shadowing" not in done.stderr
