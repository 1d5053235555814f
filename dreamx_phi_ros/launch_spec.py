"""What the launch files start, as data: each node's executable, parameters and remappings.

``ros2 launch dreamx_phi_ros predictor.launch.py`` and ``ros2 launch dreamx_phi_ros
live.launch.py`` (the files in ``launch/``, installed into ``share/dreamx_phi_ros/launch``) are
one line each: :func:`launch_description` of their argument table and of the function that turns
the arguments' values into :class:`NodeSpec`s. Everything but that last step lives here in plain
functions, so that it is tested without the launch packages (they are not on PyPI).

Camera topics follow image_transport's convention: a base topic (``/camera/image``) carries raw
``sensor_msgs/Image`` and ``<base>/compressed`` the ``CompressedImage`` stream, so one remapping
argument serves either of the predictor's transports.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.shipped import default_model
from dreamx_phi_ros.trained_on import camera_for, frame_period_for
from model.config import ModelConfig
from model.errors import ModelConfigError

__all__ = ["LIVE_ARGUMENTS", "PREDICTOR_ARGUMENTS", "LaunchSpecError", "NodeSpec", "flag",
           "integer", "launch_description", "live_from_arguments", "live_specs",
           "predictor_from_arguments", "predictor_spec", "real"]

PACKAGE = "dreamx_phi_ros"
PREDICTOR_IMAGE = "observation/image"
"""The predictor's raw camera subscription; the compressed one is this plus ``/compressed``."""
LIVE_PREDICTOR: dict[str, Any] = {"max_plan_age": 1.0, "plan_queue_depth": 1, "max_batch": 1}
"""The predictor's settings on the live graph (also `dreamx-phi demo --live`'s): the simulator
plans every tick, each plan from its own image, faster than a CPU rollout, so each rollout takes
the newest plan (a newer one replaces a waiting one, counted as `overflow`) and older plans are
moot."""


class LaunchSpecError(DreamXError):
    """A launch argument is not one the nodes can be started with."""


@dataclass(frozen=True)
class NodeSpec:
    """One node to start: ``lib/dreamx_phi_ros/<executable>`` with these ROS arguments."""

    executable: str
    name: str
    parameters: tuple[str | dict[str, Any], ...] = ()
    """Parameter files and dictionaries, in order: later ones override earlier ones."""
    remappings: tuple[tuple[str, str], ...] = ()


def flag(name: str, text: str) -> bool:
    """A launch argument that is ``true`` or ``false`` (any case), as ROS parameters read them."""
    if text.lower() not in ("true", "false"):
        raise LaunchSpecError(f"{name}:={text!r}: expected true or false")
    return text.lower() == "true"


def integer(name: str, text: str) -> int:
    """A launch argument that is an integer."""
    try:
        return int(text)
    except ValueError:
        raise LaunchSpecError(f"{name}:={text!r}: expected an integer") from None


def real(name: str, text: str) -> float:
    """A launch argument that is a number."""
    try:
        return float(text)
    except ValueError:
        raise LaunchSpecError(f"{name}:={text!r}: expected a number") from None


def camera_remappings(subscription: str, camera: str) -> tuple[tuple[str, str], ...]:
    """Remap a raw image subscription and its ``/compressed`` sibling onto a camera's topics."""
    camera = camera.rstrip("/")
    if not camera:
        return ()
    if camera.endswith("/compressed"):
        raise LaunchSpecError(f"camera {camera!r}: give the base topic (without /compressed); "
                              "the compressed stream is read from <camera>/compressed")
    return ((subscription, camera), (f"{subscription}/compressed", f"{camera}/compressed"))


def predictor_spec(*, checkpoint: str = "", params_file: str = "", camera: str = "",
                   image_transport: str = "", device: str = "", use_sim_time: bool | None = None,
                   extra: dict[str, Any] | None = None) -> NodeSpec:
    """The predictor node: ``params_file`` first, then each argument that is set (an empty one
    leaves the file's value, or the node's default, in place), then ``extra`` parameters."""
    if image_transport not in ("", "raw", "compressed"):
        raise LaunchSpecError(f"image_transport {image_transport!r}: expected raw or compressed")
    overrides: dict[str, Any] = {}
    if checkpoint:
        overrides["checkpoint"] = checkpoint
    if image_transport:
        overrides["image_transport"] = image_transport
    if device:
        overrides["device"] = device
    if use_sim_time is not None:
        overrides["use_sim_time"] = use_sim_time
    overrides.update(extra or {})
    parameters: tuple[str | dict[str, Any], ...] = (
        *((params_file,) if params_file else ()), *((overrides,) if overrides else ()))
    return NodeSpec("predictor", "predictor", parameters,
                    camera_remappings(PREDICTOR_IMAGE, camera))


def _model_config(checkpoint: str) -> tuple[Path, ModelConfig]:
    folder = Path(checkpoint) if checkpoint else default_model(
        "pass checkpoint:=DIR to launch a model folder")
    try:
        return folder, ModelConfig.load_json(folder / "config.json")
    except ModelConfigError as exc:
        raise LaunchSpecError(f"cannot read the model in {folder}: {exc}") from exc


def live_specs(*, checkpoint: str = "", task: str = "transfer_cube", variant: str = "clean",
               seed: int = 0, camera: str = "", rate: float = 1.0) -> tuple[NodeSpec, NodeSpec]:
    """The simulator and the predictor on one graph, as ``dreamx-phi demo --live`` wires them.

    The simulator renders ``camera`` (by default the one the model was trained on) at twice the
    model's size and plans ``max_frames - 1`` poses ahead at the model's frame period, so each
    of its plans is one model window; the predictor reads that camera's compressed stream.
    """
    folder, config = _model_config(checkpoint)
    camera = camera_for(config.trained_on, camera or None, model=str(folder))
    sim = NodeSpec("sim", "sim", ({
        "task": task, "variant": variant, "seed": seed, "cameras": [camera],
        "height": 2 * config.height, "width": 2 * config.width,
        "plan_period": frame_period_for(config.trained_on),
        "plan_horizon": config.max_frames - 1, "rate": rate,
    },))
    predictor = predictor_spec(checkpoint=str(folder), image_transport="compressed",
                               camera=f"observation/{camera}/image",
                               extra=LIVE_PREDICTOR)
    return sim, predictor


Arguments = Mapping[str, tuple[str, str]]
"""A launch file's arguments: name -> (default, description)."""

PREDICTOR_ARGUMENTS: Arguments = {
    "checkpoint": ("", "model folder; empty: the model shipped with the package"),
    "params_file": ("", "parameters file; empty: the package's installed config/predictor.yaml"),
    "camera": ("", "base image topic of the camera (compressed on <camera>/compressed)"),
    "image_transport": ("", "raw or compressed; empty: the parameters file's"),
    "device": ("", "torch device; empty: the parameters file's"),
    "use_sim_time": ("", "true: follow /clock; false: the system clock"),
}
LIVE_ARGUMENTS: Arguments = {
    "checkpoint": ("", "model folder; empty: the model shipped with the package"),
    "task": ("transfer_cube", "transfer_cube or insertion"),
    "variant": ("clean", "clean or randomised"),
    "seed": ("0", "seed of the first episode"),
    "camera": ("", "simulator camera; empty: the one the model was trained on"),
    "rate": ("1.0", "simulated seconds per wall-clock second"),
}


def installed_params_file() -> str:
    """``share/dreamx_phi_ros/config/predictor.yaml`` of the installed package (ament index)."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        return str(Path(get_package_share_directory(PACKAGE)) / "config" / "predictor.yaml")
    except PackageNotFoundError as exc:
        raise LaunchSpecError(f"{PACKAGE} is not in the ament index (AMENT_PREFIX_PATH): pass "
                              "params_file:=FILE") from exc
    except OSError as exc:  # ament_index_python's error for an unset AMENT_PREFIX_PATH
        raise LaunchSpecError("AMENT_PREFIX_PATH is not set, so the installed predictor.yaml "
                              "cannot be found: source the install's setup script or pass "
                              "params_file:=FILE") from exc


def predictor_from_arguments(values: Mapping[str, str]) -> list[NodeSpec]:
    """`predictor.launch.py`: the predictor node from its arguments' text values."""
    return [predictor_spec(checkpoint=values["checkpoint"],
                           params_file=values["params_file"] or installed_params_file(),
                           camera=values["camera"], image_transport=values["image_transport"],
                           device=values["device"],
                           use_sim_time=(flag("use_sim_time", values["use_sim_time"])
                                         if values["use_sim_time"] else None))]


def live_from_arguments(values: Mapping[str, str]) -> list[NodeSpec]:
    """`live.launch.py`: the simulator and the predictor from the arguments' text values."""
    return list(live_specs(checkpoint=values["checkpoint"], task=values["task"],
                           variant=values["variant"], seed=integer("seed", values["seed"]),
                           camera=values["camera"], rate=real("rate", values["rate"])))


def launch_description(arguments: Arguments,
                       specs: Callable[[Mapping[str, str]], Sequence[NodeSpec]]) -> Any:
    """A launch description that declares ``arguments`` and, at launch time, starts a launch_ros
    ``Node`` for each spec of ``specs(values)``. Imports the launch packages, which a ROS 2
    install that runs ``ros2 launch`` has."""
    from launch import LaunchContext, LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    def nodes(context: LaunchContext) -> list[Node]:
        values = {name: LaunchConfiguration(name).perform(context) for name in arguments}
        return [Node(package=PACKAGE, executable=spec.executable, name=spec.name,
                     parameters=list(spec.parameters), remappings=list(spec.remappings),
                     output="screen", emulate_tty=True) for spec in specs(values)]

    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=text)
          for name, (default, text) in arguments.items()),
        OpaqueFunction(function=nodes),
    ])
