"""What the launch files start, as data: each node's executable, parameters and remappings.

``ros2 launch dreamx_phi_ros predictor.launch.py`` and ``ros2 launch dreamx_phi_ros
live.launch.py`` (the files in ``launch/``, installed into ``share/dreamx_phi_ros/launch``) turn
these specs into launch_ros ``Node`` actions. The wiring lives here, in plain functions, so that
it is tested without the launch packages (they are not on PyPI).

Camera topics follow image_transport's convention: a base topic (``/camera/image``) carries raw
``sensor_msgs/Image`` and ``<base>/compressed`` the ``CompressedImage`` stream, so one remapping
argument serves either of the predictor's transports.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.shipped import default_model
from dreamx_phi_ros.trained_on import camera_for, frame_period_for
from model.config import ModelConfig
from model.errors import ModelConfigError

__all__ = ["LaunchSpecError", "NodeSpec", "flag", "integer", "live_specs", "predictor_spec", "real"]

PACKAGE = "dreamx_phi_ros"
PREDICTOR_IMAGE = "observation/image"
"""The predictor's raw camera subscription; the compressed one is this plus ``/compressed``."""
LIVE_PLAN_AGE_S = 1.0
"""The live graph's ``max_plan_age``: the simulator plans every tick, so older plans are moot."""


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
                   image_transport: str = "", device: str = "", use_sim_time: bool = False,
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
    if use_sim_time:
        overrides["use_sim_time"] = True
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
                               extra={"max_plan_age": LIVE_PLAN_AGE_S})
    return sim, predictor
