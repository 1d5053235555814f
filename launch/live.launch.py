"""`ros2 launch dreamx_phi_ros live.launch.py`: the simulator and the predictor on one graph.

The simulator runs scripted episodes and is the planner: each 10 Hz tick it publishes the
camera, the instruction and the next plan (one model window long), which the predictor serves
on `prediction/image`, `prediction/filmstrip` and `prediction/rollout`. View the filmstrip next
to the simulator's camera in rviz or Foxglove. `dreamx-phi demo --live` runs the same graph in
one process and prints a summary.

Arguments (`name:=value`):
  checkpoint  model folder; "" = the model shipped with the package
  task        transfer_cube | insertion
  variant     clean | randomised
  seed        first episode's seed
  camera      simulator camera to predict from; "" = the one the model was trained on
  rate        simulated seconds per wall-clock second

The wiring is `dreamx_phi_ros.launch_spec.live_specs`.
"""

from __future__ import annotations

from launch import LaunchContext, LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from dreamx_phi_ros.launch_spec import PACKAGE, integer, live_specs, real

ARGUMENTS = {
    "checkpoint": ("", "model folder; empty: the model shipped with the package"),
    "task": ("transfer_cube", "transfer_cube or insertion"),
    "variant": ("clean", "clean or randomised"),
    "seed": ("0", "seed of the first episode"),
    "camera": ("", "simulator camera; empty: the one the model was trained on"),
    "rate": ("1.0", "simulated seconds per wall-clock second"),
}


def _nodes(context: LaunchContext) -> list[Node]:
    value = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    specs = live_specs(checkpoint=value["checkpoint"], task=value["task"],
                       variant=value["variant"], seed=integer("seed", value["seed"]),
                       camera=value["camera"], rate=real("rate", value["rate"]))
    return [Node(package=PACKAGE, executable=spec.executable, name=spec.name,
                 parameters=list(spec.parameters), remappings=list(spec.remappings),
                 output="screen", emulate_tty=True) for spec in specs]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=text)
          for name, (default, text) in ARGUMENTS.items()),
        OpaqueFunction(function=_nodes),
    ])
