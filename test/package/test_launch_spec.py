"""The launch files' wiring (`dreamx_phi_ros.launch_spec`) and the files themselves.

The launch packages are not on PyPI, so each file is checked here as source (it is its argument
table and its function); where `launch_ros` is importable, the last test also builds its nodes.
"""

from __future__ import annotations

import ast
import importlib.util
from collections.abc import Mapping
from pathlib import Path

import pytest

from dreamx_phi_ros.launch_spec import (
    LIVE_ARGUMENTS,
    PREDICTOR_ARGUMENTS,
    LaunchSpecError,
    NodeSpec,
    flag,
    integer,
    live_from_arguments,
    live_specs,
    predictor_from_arguments,
    predictor_spec,
    real,
)
from dreamx_phi_ros.predictor.config import PARAMETERS as PREDICTOR_PARAMETERS
from dreamx_phi_ros.shipped import DEFAULT_MODEL
from dreamx_phi_ros.sim.node import PARAMETERS as SIM_PARAMETERS
from model.config import ModelConfig

LAUNCH = Path(__file__).resolve().parents[2] / "launch"
# rclpy declares use_sim_time on every node
KNOWN = {"predictor": {s.name for s in PREDICTOR_PARAMETERS} | {"use_sim_time"},
         "sim": set(SIM_PARAMETERS) | {"use_sim_time"}}


def _parameter_names(spec: NodeSpec) -> set[str]:
    return {name for p in spec.parameters if isinstance(p, dict) for name in p}


def test_the_predictor_alone_keeps_the_parameters_file() -> None:
    assert predictor_spec() == NodeSpec("predictor", "predictor")
    spec = predictor_spec(params_file="p.yaml", image_transport="compressed", device="cuda",
                          use_sim_time=True, extra={"max_batch": 2})
    assert spec.parameters == ("p.yaml", {"image_transport": "compressed", "device": "cuda",
                                          "use_sim_time": True, "max_batch": 2})
    assert _parameter_names(spec) <= KNOWN["predictor"]


def test_one_camera_argument_remaps_both_transports() -> None:
    spec = predictor_spec(camera="/camera/color/image_raw/")
    assert spec.remappings == (("observation/image", "/camera/color/image_raw"),
                               ("observation/image/compressed", "/camera/color/image_raw/compressed"))
    with pytest.raises(LaunchSpecError, match="give the base topic"):
        predictor_spec(camera="/camera/image/compressed")
    with pytest.raises(LaunchSpecError, match="image_transport 'jpeg'"):
        predictor_spec(image_transport="jpeg")


def test_the_live_graph_follows_the_shipped_model() -> None:
    config = ModelConfig.load_json(DEFAULT_MODEL / "config.json")
    sim, predictor = live_specs(task="insertion", seed=7, rate=0.5)
    (values,) = sim.parameters
    assert isinstance(values, dict)
    assert values["cameras"] == list(config.trained_on.cameras)
    assert (values["height"], values["width"]) == (2 * config.height, 2 * config.width)
    assert values["plan_horizon"] == config.max_frames - 1
    assert values["plan_period"] == pytest.approx(config.trained_on.frame_period_s)
    assert (values["task"], values["seed"], values["rate"]) == ("insertion", 7, 0.5)
    camera = config.trained_on.cameras[0]
    assert dict(predictor.remappings) == {
        "observation/image": f"observation/{camera}/image",
        "observation/image/compressed": f"observation/{camera}/image/compressed"}
    assert predictor.parameters[-1] == {"checkpoint": str(DEFAULT_MODEL),
                                        "image_transport": "compressed", "max_plan_age": 1.0,
                                        "plan_queue_depth": 1, "max_batch": 1}
    assert _parameter_names(sim) <= KNOWN["sim"]
    assert _parameter_names(predictor) <= KNOWN["predictor"]


def test_the_live_graph_refuses_a_folder_without_a_model(tmp_path: Path) -> None:
    with pytest.raises(LaunchSpecError, match=r"cannot read the model in .*config\.json"):
        live_specs(checkpoint=str(tmp_path))


def test_launch_argument_values_are_checked() -> None:
    assert flag("use_sim_time", "True") is True
    assert flag("use_sim_time", "false") is False
    assert integer("seed", "12") == 12
    assert real("rate", "2") == 2.0
    with pytest.raises(LaunchSpecError, match=r"use_sim_time:='yes': expected true or false"):
        flag("use_sim_time", "yes")
    with pytest.raises(LaunchSpecError, match="seed:='1.5': expected an integer"):
        integer("seed", "1.5")
    with pytest.raises(LaunchSpecError, match="rate:='fast': expected a number"):
        real("rate", "fast")


def _defaults(arguments: Mapping[str, tuple[str, str]]) -> dict[str, str]:
    return {name: default for name, (default, _) in arguments.items()}


def test_the_launch_arguments_reach_the_nodes(tmp_path: Path) -> None:
    values = {**_defaults(PREDICTOR_ARGUMENTS), "params_file": "p.yaml", "camera": "/cam/image",
              "use_sim_time": "true"}
    (spec,) = predictor_from_arguments(values)
    assert spec.parameters == ("p.yaml", {"use_sim_time": True})
    assert spec.remappings[0] == ("observation/image", "/cam/image")
    # false is written too: it overrides a parameters file that turns sim time on
    (spec,) = predictor_from_arguments({**values, "use_sim_time": "false"})
    assert spec.parameters == ("p.yaml", {"use_sim_time": False})
    (spec,) = predictor_from_arguments({**values, "use_sim_time": ""})
    assert spec.parameters == ("p.yaml",)
    with pytest.raises(LaunchSpecError, match="use_sim_time:='1'"):
        predictor_from_arguments({**values, "use_sim_time": "1"})
    sim, _ = live_from_arguments({**_defaults(LIVE_ARGUMENTS), "seed": "3", "rate": "2"})
    assert isinstance(sim.parameters[0], dict)
    assert (sim.parameters[0]["seed"], sim.parameters[0]["rate"]) == (3, 2.0)
    with pytest.raises(LaunchSpecError, match="seed:='x'"):
        live_from_arguments({**_defaults(LIVE_ARGUMENTS), "seed": "x"})


def test_an_empty_params_file_is_the_installed_one(monkeypatch: pytest.MonkeyPatch,
                                                    tmp_path: Path) -> None:
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    with pytest.raises(LaunchSpecError, match="AMENT_PREFIX_PATH is not set"):
        predictor_from_arguments(_defaults(PREDICTOR_ARGUMENTS))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path))
    with pytest.raises(LaunchSpecError, match="not in the ament index"):
        predictor_from_arguments(_defaults(PREDICTOR_ARGUMENTS))
    marker = tmp_path / "share" / "ament_index" / "resource_index" / "packages" / "dreamx_phi_ros"
    marker.parent.mkdir(parents=True)
    marker.touch()
    (tmp_path / "share" / "dreamx_phi_ros").mkdir()
    (spec,) = predictor_from_arguments(_defaults(PREDICTOR_ARGUMENTS))
    assert spec.parameters == (str(tmp_path / "share" / "dreamx_phi_ros" / "config" / "predictor.yaml"),)


@pytest.mark.parametrize(("file", "names"), [
    ("predictor.launch.py", {"PREDICTOR_ARGUMENTS", "predictor_from_arguments"}),
    ("live.launch.py", {"LIVE_ARGUMENTS", "live_from_arguments"})])
def test_each_launch_file_is_its_table_and_its_function(file: str, names: set[str]) -> None:
    imported = {alias.name for node in ast.walk(ast.parse((LAUNCH / file).read_text()))
                if isinstance(node, ast.ImportFrom) and node.module == "dreamx_phi_ros.launch_spec"
                for alias in node.names}
    assert imported == names | {"launch_description"}
    assert sorted(p.name for p in LAUNCH.iterdir() if p.suffix == ".py") == [
        "live.launch.py", "predictor.launch.py"]


def test_the_launch_files_build_their_nodes() -> None:
    pytest.importorskip("launch_ros", reason="the ROS 2 launch packages are not installed")
    from launch import LaunchContext
    from launch.actions import OpaqueFunction

    for file, executables in (("predictor.launch.py", ["predictor"]),
                              ("live.launch.py", ["sim", "predictor"])):
        spec = importlib.util.spec_from_file_location(file.replace(".", "_"), LAUNCH / file)
        assert spec is not None
        assert spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        context = LaunchContext()
        entities = module.generate_launch_description().entities
        for entity in entities:
            if not isinstance(entity, OpaqueFunction):
                entity.visit(context)  # declares the argument's default
        (opaque,) = [e for e in entities if isinstance(e, OpaqueFunction)]
        nodes = opaque.execute(context)
        assert [n.node_executable for n in nodes] == executables
