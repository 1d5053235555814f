"""Run a plan in a world and record what happens, one :class:`Step` per recorded control step.

Timing: control step i spans [i * dt, (i + 1) * dt]; before it the arms are commanded to the
plan's state at (i + 1) * dt. A step is recorded at t = i * dt for i = 0, r, 2r, ... (r =
``record_every``), including t = 0 and the end of the episode. The recorded plan at time t is the
commanded state at t + k * plan_period, k = 0..plan_horizon (pose 0 is the command for "now",
within millimetres of the measured TCP once the weld has settled).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from dreamx_phi_ros.sim import geometry as geo
from dreamx_phi_ros.sim.config import RecordConfig, SceneConfig
from dreamx_phi_ros.sim.policies import Plan
from dreamx_phi_ros.sim.render import CameraModel, Frame, SceneRenderer
from dreamx_phi_ros.sim.scene import ARMS
from dreamx_phi_ros.sim.tasks import Outcome, outcome
from dreamx_phi_ros.sim.world import World


def seconds_to_ns(seconds: float) -> int:
    return round(seconds * 1e9)


@dataclass(frozen=True, slots=True)
class Step:
    """Everything recorded at one instant."""

    stamp_ns: int
    """Simulation time."""
    frames: dict[str, Frame]
    cameras: dict[str, CameraModel]
    tcp_pos: np.ndarray
    """(2, 3) measured TCP positions, arms [left, right], world frame."""
    tcp_quat_xyzw: np.ndarray
    """(2, 4) measured TCP orientations."""
    grippers: np.ndarray
    """(2,) measured openings in [0, 1]."""
    plan_poses: np.ndarray
    """(2, H + 1, 4, 4) planned TCP poses at stamp + k * plan_period."""
    plan_grippers: np.ndarray
    """(2, H + 1) planned openings."""
    plan_period_ns: int
    instruction: str


def measure(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measured TCP positions (2, 3), orientations xyzw (2, 4), openings (2,)."""
    pos = np.empty((2, 3))
    quat = np.empty((2, 4))
    grip = np.empty(2)
    for a, arm in enumerate(ARMS):
        p, q = world.tcp(arm)
        pos[a], quat[a], grip[a] = p, geo.wxyz_to_xyzw(q), world.gripper(arm)
    return pos, quat, grip


def observe(world: World, renderer: SceneRenderer | None, plan: Plan, record: RecordConfig,
            instruction: str, stamp_ns: int) -> Step:
    """The :class:`Step` of the world's current state."""
    frames: dict[str, Frame] = {}
    cameras: dict[str, CameraModel] = {}
    if renderer is not None:
        for cam in renderer.config.cameras:
            frames[cam] = renderer.render(cam)
            cameras[cam] = renderer.camera(cam)
    pos, quat, grip = measure(world)
    poses, grippers = plan.sample(world.time, record.plan_period, record.plan_horizon + 1)
    return Step(stamp_ns=stamp_ns, frames=frames, cameras=cameras, tcp_pos=pos,
                tcp_quat_xyzw=quat, grippers=grip, plan_poses=poses, plan_grippers=grippers,
                plan_period_ns=seconds_to_ns(record.plan_period), instruction=instruction)


def command(world: World, plan: Plan, t: float) -> None:
    """Command both arms to the plan's state at time ``t``."""
    for arm in ARMS:
        pos, quat, g = plan.at(arm, t)
        world.command(arm, pos, quat, g)


def run_episode(world: World, plan: Plan, renderer: SceneRenderer | None, scene: SceneConfig,
                record: RecordConfig, *, first_step: int = 0,
                time_offset_ns: int = 0) -> Iterator[Step]:
    """Step ``world`` from control step ``first_step`` to the end, yielding recorded steps.

    The world must be at control step ``first_step`` already (fresh from a reset, or restored).
    Stamps are ``time_offset_ns`` + simulation time. Call :func:`episode_outcome` afterwards.
    """
    dt = scene.control_period
    for i in range(first_step, scene.steps + 1):
        if i % record.record_every == 0 or i == scene.steps:
            yield observe(world, renderer, plan, record, scene.instruction,
                          time_offset_ns + seconds_to_ns(i * dt))
        if i == scene.steps:
            break
        command(world, plan, (i + 1) * dt)
        world.step()


def episode_outcome(world: World) -> Outcome:
    """Success and final object pose of the world's current state."""
    return outcome(world)
