"""`ros2 launch dreamx_phi_ros predictor.launch.py`: the predictor node, its parameters file and
its camera.

Arguments (`name:=value`; an empty one keeps the parameters file's value):
  checkpoint       model folder; "" = the model shipped with the package
  params_file      parameters file; default: the package's config/predictor.yaml
  camera           the camera's base image topic (raw on it, compressed on <camera>/compressed)
  image_transport  raw | compressed
  device           torch device (cpu, cuda, cuda:1, ...)
  use_sim_time     true | false

Example: `ros2 launch dreamx_phi_ros predictor.launch.py camera:=/camera/color/image_raw
image_transport:=compressed`. The wiring is `dreamx_phi_ros.launch_spec.predictor_spec`.
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchContext, LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from dreamx_phi_ros.launch_spec import PACKAGE, flag, predictor_spec

ARGUMENTS = {
    "checkpoint": ("", "model folder; empty: the model shipped with the package"),
    "params_file": (os.path.join(get_package_share_directory(PACKAGE), "config", "predictor.yaml"),
                    "the predictor's parameters file"),
    "camera": ("", "base image topic of the camera (compressed on <camera>/compressed)"),
    "image_transport": ("", "raw or compressed; empty: the parameters file's"),
    "device": ("", "torch device; empty: the parameters file's"),
    "use_sim_time": ("false", "follow /clock"),
}


def _nodes(context: LaunchContext) -> list[Node]:
    value = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    spec = predictor_spec(checkpoint=value["checkpoint"], params_file=value["params_file"],
                          camera=value["camera"], image_transport=value["image_transport"],
                          device=value["device"],
                          use_sim_time=flag("use_sim_time", value["use_sim_time"]))
    return [Node(package=PACKAGE, executable=spec.executable, name=spec.name,
                 parameters=list(spec.parameters), remappings=list(spec.remappings),
                 output="screen", emulate_tty=True)]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=text)
          for name, (default, text) in ARGUMENTS.items()),
        OpaqueFunction(function=_nodes),
    ])
