"""The predictor as a process: params file, default and missing checkpoint, clean shutdown."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import rclpy
import yaml
from predictor_doubles import EncodingPredictor
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterValueException

from dreamx_phi_ros.predictor.config import PARAMETERS, NodeConfig
from dreamx_phi_ros.predictor.node import PredictorNode

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "predictor.yaml"


def test_shipped_params_file_lists_every_parameter_with_its_default() -> None:
    values = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
    assert sorted(values) == sorted(spec.name for spec in PARAMETERS)
    for spec in PARAMETERS:
        assert values[spec.name] == spec.default, spec.name


def test_params_file_is_loaded_with_ros_args(tmp_path: Path) -> None:
    values = yaml.safe_load(CONFIG.read_text())
    values["/**"]["ros__parameters"].update(max_batch=3, arms=["right"], plan_period=0.05)
    path = tmp_path / "predictor.yaml"
    path.write_text(yaml.safe_dump(values))
    context = Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=context)
    try:
        node = PredictorNode(predictor=EncodingPredictor(), context=context)
        try:
            assert node.config.max_batch == 3
            assert node.config.arms == ("right",)
            assert node.config.plan_period == pytest.approx(0.05)
            descriptor = node.describe_parameter("max_batch")
            assert (descriptor.integer_range[0].from_value,
                    descriptor.integer_range[0].to_value) == (1, 64)
            assert descriptor.read_only
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_a_parameter_the_node_does_not_have_is_warned_about(
        tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "predictor.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"max_bach": 3}}}))
    context = Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path), "-p", "use_sim_time:=false"],
               context=context)
    try:
        node = PredictorNode(predictor=EncodingPredictor(), context=context)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    logged = capfd.readouterr().err
    assert "parameter max_bach is not a predictor parameter and is ignored (did you mean " \
           "max_batch?)" in logged
    assert "use_sim_time is not" not in logged


def test_out_of_range_parameter_is_refused() -> None:
    context = Context()
    rclpy.init(args=["--ros-args", "-p", "max_batch:=500"], context=context)
    try:
        with pytest.raises(InvalidParameterValueException, match="max_batch"):
            PredictorNode(predictor=EncodingPredictor(), context=context)
    finally:
        rclpy.try_shutdown(context=context)


def test_an_integer_for_a_float_parameter_is_taken_as_a_float(tmp_path: Path) -> None:
    path = tmp_path / "predictor.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"plan_period": 1}}}))
    context = Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path), "-p", "plan_timeout:=2"],
               context=context)
    try:
        node = PredictorNode(predictor=EncodingPredictor(), context=context)
        try:
            assert node.config.plan_period == 1.0
            assert isinstance(node.config.plan_period, float)
            assert node.config.plan_timeout == 2.0
            assert node.info()["plan_period_s"] == 1.0
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


@pytest.fixture
def main_in_process() -> Iterator[None]:
    """``main`` initialises rclpy's default context, which installs its signal handlers."""
    from rclpy.signals import uninstall_signal_handlers

    yield
    uninstall_signal_handlers()


@pytest.mark.parametrize(
    ("argument", "message"),
    [
        ("arms:=[]", r"bad parameter: The parameter 'arms' is not initialized: arms; an empty "
                     r"list \(\[\]\) has no type"),
        ("max_batch:=2.5", r"bad parameter: Trying to set parameter 'max_batch' to '2.5' of type "
                           r"'DOUBLE', expecting type 'INTEGER': max_batch"),
        ("max_batch:=500", r"bad parameter: Invalid parameter value \(500\) .* max_batch"),
        ("plan_period:=abc", r"parameter plan_period='abc': expected a number, e\.g\. 0\.0"),
        ("plan_timeout:=100", r"parameter plan_timeout=100\.0: expected a value in "
                              r"\[0\.001, 60\.0\]"),
        ("goal_topic:=goal image", r"parameter goal_topic='goal image': Invalid topic name: "
                                   r"topic name must not contain characters other than"),
    ],
)
def test_main_reports_a_refused_parameter_in_one_line_with_status_2(
        argument: str, message: str, main_in_process: None,
        capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.predictor.node import main

    status = main(["predictor", "--ros-args", "-p", argument], predictor=EncodingPredictor())
    error = capsys.readouterr().err
    assert status == 2, error
    assert re.search(f"^predictor: error: {message}", error), error
    assert "Traceback" not in error


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--params-file", "no_such_file.yaml"],
         r"Couldn't parse params file: '--params-file no_such_file\.yaml'\. Error: Error opening "
         r"YAML file$"),
        (["-p", "max_batch"], r"Couldn't parse parameter override rule: '-p max_batch'"),
        (["-r"], r"Couldn't parse trailing -r flag\. No remap rule found\.$"),
    ],
)
def test_main_reports_bad_ros_arguments_in_one_line_with_status_2(
        arguments: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.predictor.node import main
    from dreamx_phi_ros.sim.node import main as sim_main

    status = main(["predictor", "--ros-args", *arguments], predictor=EncodingPredictor())
    error = capsys.readouterr().err
    assert status == 2, error
    assert re.search(f"^predictor: error: bad ROS arguments: {message}", error), error
    assert "Traceback" not in error
    assert " at /" not in error
    assert len(error.splitlines()) == 1
    assert sim_main(["--ros-args", *arguments]) == 2
    assert capsys.readouterr().err.startswith("sim: error: bad ROS arguments: ")


def test_a_device_torch_cannot_use_is_refused_before_the_weights_load(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from dreamx_phi_ros.predictor.api import load_predictor
    from dreamx_phi_ros.predictor.config import ConfigError

    torch = pytest.importorskip("torch")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    # The folder does not exist: the device is refused first, not the checkpoint.
    with pytest.raises(ConfigError, match=r"parameter device='cuda': CUDA is not available here"):
        load_predictor("/no/such/model", device="cuda", dtype="float32")
    with pytest.raises(ConfigError, match=r"parameter device='foo': not a torch device \("):
        load_predictor("/no/such/model", device="foo", dtype="float32")
    if not torch.backends.mps.is_available():  # a device type torch parses, this build lacks
        with pytest.raises(ConfigError, match=r"parameter device='mps': this torch build cannot "
                                              r"use it \(.*\); use device cpu or cuda"):
            load_predictor("/no/such/model", device="mps", dtype="float32")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ConfigError, match=r"parameter device='cuda:1': this machine has 1 CUDA "
                                          r"device\(s\), cuda:0 to cuda:0"):
        load_predictor("/no/such/model", device="cuda:1", dtype="float32")


def test_config_errors_name_field_value_and_expectation() -> None:
    from dreamx_phi_ros.predictor.config import ConfigError

    with pytest.raises(ConfigError, match=r"parameter dtype='float8': expected one of"):
        NodeConfig(dtype="float8")
    with pytest.raises(ConfigError, match=r"parameter arms=\['left', 'left'\]"):
        NodeConfig(arms=("left", "left"))
    with pytest.raises(ConfigError, match=r"parameter max_horizon=1: expected 0"):
        NodeConfig(max_horizon=1)
    with pytest.raises(ConfigError, match=r"unknown predictor parameters \['max_btach'\]"):
        NodeConfig.from_values({"max_btach": 2})


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "test" / "predictor")])
    return env


def test_an_empty_checkpoint_serves_the_shipped_default_model() -> None:
    from rclpy.parameter import Parameter

    from dreamx_phi_ros import shipped

    torch = pytest.importorskip("torch")
    torch.set_num_threads(2)
    context = Context()
    rclpy.init(context=context)
    try:
        node = PredictorNode(context=context, parameter_overrides=[
            Parameter("warmup", value=False)])
        try:
            assert torch.get_num_threads() == 1  # the `threads` parameter's default
            info = node.info()
            assert node.config.checkpoint == ""
            assert node.model_name == "sim-small"
            assert info["image_size"] == [96, 128]
            assert info["max_frames"] == 17
            assert info["trained_on_cameras"] == ["angle"]
            assert shipped.default_model("-") == shipped.DEFAULT_MODEL
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_no_checkpoint_and_no_shipped_model_is_a_clear_error(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dreamx_phi_ros import shipped
    from dreamx_phi_ros.shipped import NoDefaultModelError

    monkeypatch.setattr(shipped, "DEFAULT_MODEL", tmp_path / "default_model")
    context = Context()
    rclpy.init(context=context)
    try:
        with pytest.raises(NoDefaultModelError, match=r"no default model is shipped in .*"
                           r"default_model \(config.json missing\); pass --ros-args -p checkpoint:=FOLDER"):
            PredictorNode(context=context)
    finally:
        rclpy.try_shutdown(context=context)


def test_decoder_tiny_needs_a_checkpoint_with_a_tiny_decoder(tmp_path: Path) -> None:
    from rclpy.parameter import Parameter

    from dreamx_phi_ros.errors import DreamXError

    pytest.importorskip("torch")
    from model.checkpoint import build_model, save_checkpoint
    from model.config import preset

    folder = save_checkpoint(tmp_path / "tiny", build_model(preset("tiny"), seed=0))
    context = Context()
    rclpy.init(context=context)
    try:
        with pytest.raises(DreamXError, match=r"cannot load the model from .*tiny: .*"
                                              r"tiny_decoder: no tiny decoder here"):
            PredictorNode(context=context, parameter_overrides=[
                Parameter("checkpoint", value=str(folder)), Parameter("decoder", value="tiny")])
    finally:
        rclpy.try_shutdown(context=context)


def test_a_missing_checkpoint_folder_is_a_clear_error() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "dreamx_phi_ros.predictor.node", "--ros-args", "-p",
         "checkpoint:=/no/such/model"], capture_output=True, text=True, timeout=60, env=_env(),
        cwd=ROOT,
    )
    assert result.returncode == 2
    assert "predictor: error: cannot load the model from /no/such/model" in result.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_shuts_the_node_down_cleanly(sig: signal.Signals) -> None:
    process = subprocess.Popen(
        [sys.executable, str(ROOT / "test" / "predictor" / "predictor_double_main.py")],
        stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT,
    )
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        assert process.stderr is not None
        for line in process.stderr:
            lines.put(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 60
        while not any("serving encoding-double" in line for line in seen):
            remaining = deadline - time.monotonic()
            if remaining <= 0 or (process.poll() is not None and lines.empty()):
                raise AssertionError(f"the node never said it serves: {''.join(seen)}")
            try:
                seen.append(lines.get(timeout=min(remaining, 0.5)))
            except queue.Empty:
                continue
        time.sleep(0.3)
        process.send_signal(sig)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.send_signal(signal.SIGUSR1)  # the double dumps its threads' stacks
            time.sleep(2.0)
            while not lines.empty():
                seen.append(lines.get())
            raise AssertionError(f"the node did not exit within 30 s of {sig.name}; its "
                                 f"stderr and stacks:\n{''.join(seen)}") from None
        reader.join(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
    while not lines.empty():
        seen.append(lines.get())
    rest = "".join(seen)
    assert process.returncode == 0, rest
    assert "shut down cleanly" in rest
    assert "Traceback" not in rest


def test_warm_up_failure_is_one_clear_error() -> None:
    from dreamx_phi_ros.errors import DreamXError

    class Broken(EncodingPredictor):
        def predict(self, *args: object, **kwargs: object) -> object:  # type: ignore[override]
            raise RuntimeError("out of memory")

    context = Context()
    rclpy.init(context=context)
    try:
        with pytest.raises(DreamXError, match="warm-up rollout of encoding-double failed on "
                           "cpu/float32: out of memory"):
            PredictorNode(predictor=Broken(), context=context)
    finally:
        rclpy.try_shutdown(context=context)
