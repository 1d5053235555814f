"""`ros2 launch dreamx_phi_ros predictor.launch.py`: the predictor node, its parameters file and
its camera.

Arguments (`name:=value`; an empty one keeps the parameters file's value):
  checkpoint       model folder; "" = the model shipped with the package
  params_file      parameters file; "" = the package's installed config/predictor.yaml
  camera           the camera's base image topic (raw on it, compressed on <camera>/compressed)
  image_transport  raw | compressed
  device           torch device (cpu, cuda, cuda:1, ...)
  use_sim_time     true | false; "" = the parameters file's value (else false)

Example: `ros2 launch dreamx_phi_ros predictor.launch.py camera:=/camera/color/image_raw
image_transport:=compressed`. The wiring is `dreamx_phi_ros.launch_spec.predictor_from_arguments`.
"""

from __future__ import annotations

from typing import Any

from dreamx_phi_ros.launch_spec import PREDICTOR_ARGUMENTS, launch_description, predictor_from_arguments


def generate_launch_description() -> Any:
    return launch_description(PREDICTOR_ARGUMENTS, predictor_from_arguments)
