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

The wiring is `dreamx_phi_ros.launch_spec.live_from_arguments`.
"""

from __future__ import annotations

from typing import Any

from dreamx_phi_ros.launch_spec import LIVE_ARGUMENTS, launch_description, live_from_arguments


def generate_launch_description() -> Any:
    return launch_description(LIVE_ARGUMENTS, live_from_arguments)
