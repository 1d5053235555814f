"""ament_python package definition, installable by colcon and by pip alike.

`ros2 run dreamx_phi_ros <exe>` resolves `<prefix>/lib/dreamx_phi_ros/<exe>`, where `<prefix>` is
found through the ament index marker `share/ament_index/resource_index/packages/dreamx_phi_ros`.
colcon honours setup.cfg's `install_scripts`; pip does not, so each ROS executable is also shipped
as a small launcher (launchers/) through `data_files`, which both installers place under the
prefix. `pip install -e` drops data_files: use `pip install .` (the Makefile does).
"""

from __future__ import annotations

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "dreamx_phi_ros"
HERE = Path(__file__).parent


def _files(folder: str, pattern: str = "*") -> list[str]:
    return sorted(str(p) for p in (HERE / folder).glob(pattern) if p.is_file())


def _relative(paths: list[str]) -> list[str]:
    return [str(Path(p).relative_to(HERE)) for p in paths]


setup(
    name=PACKAGE,
    version="0.1.0",
    # default_model/ holds data only (the shipped checkpoint and its optional tiny decoder);
    # naming the folders as packages is how setuptools installs data folders inside the package.
    packages=[*find_packages(include=[PACKAGE, f"{PACKAGE}.*", "msg_adapters", "msg_adapters.*",
                                      "model", "model.*"]),
              f"{PACKAGE}.default_model", f"{PACKAGE}.default_model.tiny_decoder"],
    package_data={f"{PACKAGE}.default_model": ["*"],
                  f"{PACKAGE}.default_model.tiny_decoder": ["*"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", _relative(_files("config", "*.yaml"))),
        (f"share/{PACKAGE}/launch", _relative(_files("launch", "*.launch.py"))),
        (f"lib/{PACKAGE}", _relative(_files("launchers"))),
        (f"share/{PACKAGE}/bags", ["bags/README.md"]),
        *[(f"share/{PACKAGE}/bags/{bag.name}", _relative(_files(f"bags/{bag.name}")))
          for bag in sorted((HERE / "bags").iterdir()) if bag.is_dir()],
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="DreamX-Phi ROS maintainers",
    maintainer_email="maintainers@dreamx-phi-ros.invalid",
    description="Action-conditioned video world model for ROS 2 (DreamX-Phi 1.0 on Wan2.2).",
    license="Apache-2.0",
    python_requires=">=3.11",
    entry_points={
        "console_scripts": [
            "dreamx-phi = dreamx_phi_ros.cli:main",
        ],
    },
)
