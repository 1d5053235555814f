"""Scripted bimanual policies as timed end-effector waypoints with interpolated SE(3) motion.

A plan holds, per arm, waypoints (time, TCP position, TCP orientation, gripper opening). Between two
waypoints the position and the opening move linearly and the orientation by slerp; after the last
waypoint the arm holds still. The waypoint schedules follow the scripted policies of the ALOHA
simulation benchmark (Zhao et al. 2023, ``scripted_policy.py``), re-timed in seconds (their 400
steps at 50 Hz = 8 s) and expressed for our TCP frame. :class:`PlanParams` exposes the knobs that
candidate plans perturb (grasp offset, gripper timing, handover height, ...).
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from dreamx_phi_ros.sim import geometry as geo
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.world import World


@dataclass(frozen=True, slots=True)
class Waypoint:
    """One timed target of an arm: TCP pose (world frame, wxyz) and gripper opening."""

    t: float
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    gripper: float


@dataclass(frozen=True, slots=True)
class ArmTrajectory:
    """Waypoints of one arm, strictly increasing in time."""

    waypoints: tuple[Waypoint, ...]

    def __post_init__(self) -> None:
        if not self.waypoints:
            raise SimError("an arm trajectory needs at least one waypoint; got none")
        times = [w.t for w in self.waypoints]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise SimError(f"waypoint times must increase strictly; got {times}")

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Commanded (position, wxyz, opening) at time ``t`` (held outside the waypoints)."""
        wps = self.waypoints
        times = [w.t for w in wps]
        k = bisect.bisect_right(times, t)
        if k == 0:
            w = wps[0]
            return np.array(w.pos), geo.quat_normalise(np.array(w.quat)), w.gripper
        if k == len(wps):
            w = wps[-1]
            return np.array(w.pos), geo.quat_normalise(np.array(w.quat)), w.gripper
        a, b = wps[k - 1], wps[k]
        u = (t - a.t) / (b.t - a.t)
        pos = (1 - u) * np.array(a.pos) + u * np.array(b.pos)
        quat = geo.slerp(np.array(a.quat), np.array(b.quat), u)
        return pos, quat, (1 - u) * a.gripper + u * b.gripper


@dataclass(frozen=True, slots=True)
class Plan:
    """A bimanual plan: one trajectory per arm, and a name (``nominal`` or a perturbation)."""

    left: ArmTrajectory
    right: ArmTrajectory
    name: str = "nominal"
    stop_at: float | None = None
    """If set, every arm freezes at its commanded state at this time (a plan that stops short)."""
    blend_from: Plan | None = None
    """If set, the plan starts as ``blend_from`` and fades into this one over ``blend_window``."""
    blend_window: tuple[float, float] = (0.0, 0.0)

    def arm(self, name: str) -> ArmTrajectory:
        return self.left if name == "left" else self.right

    def at(self, arm: str, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Commanded state of ``arm`` at time ``t``."""
        pos, quat, g = self.arm(arm).at(t if self.stop_at is None else min(t, self.stop_at))
        if self.blend_from is not None:
            start, end = self.blend_window
            w = 1.0 if t >= end else 0.0 if t <= start else (t - start) / (end - start)
            if w < 1.0:
                p0, q0, g0 = self.blend_from.at(arm, t)
                pos, quat, g = (1 - w) * p0 + w * pos, geo.slerp(q0, quat, w), (1 - w) * g0 + w * g
        return pos, quat, g

    def sample(self, t0: float, period: float, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Poses (2, count, 4, 4) and openings (2, count) at t0 + k * period, arms [left, right]."""
        poses = np.empty((2, count, 4, 4))
        grippers = np.empty((2, count))
        for a, arm in enumerate(("left", "right")):
            for k in range(count):
                pos, quat, g = self.at(arm, t0 + k * period)
                poses[a, k] = geo.pose_matrix(pos, quat)
                grippers[a, k] = g
        return poses, grippers


@dataclass(frozen=True, kw_only=True, slots=True)
class PlanParams:
    """Knobs of the scripted plans (metres, seconds); the defaults are the nominal plan."""

    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Added to the grasp position of the arm that picks the (first) object."""
    close_shift: float = 0.0
    """Seconds added to the time the picking gripper closes (negative: early, positive: late)."""
    meet_height: float = 0.0
    """Added to the height where the arms meet (handover / insertion)."""
    receive_close: bool = True
    """Whether the receiving gripper closes at the handover (transfer cube)."""

    def __post_init__(self) -> None:
        if not -2.0 <= self.close_shift <= 1.0:
            raise SimError(f"close_shift={self.close_shift} is not valid; expected [-2.0, 1.0] s")
        if not -0.1 <= self.meet_height <= 0.2:
            raise SimError(f"meet_height={self.meet_height} is not valid; expected [-0.1, 0.2] m")


def _v(x: float, y: float, z: float) -> np.ndarray:
    return np.array([x, y, z], dtype=np.float64)


def _tup3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _tup4(v: np.ndarray) -> tuple[float, float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def _interp(rows: Sequence[tuple[float, float]], t: float) -> float:
    times = [r[0] for r in rows]
    k = bisect.bisect_right(times, t)
    if k == 0:
        return rows[0][1]
    if k == len(rows):
        return rows[-1][1]
    (ta, a), (tb, b) = rows[k - 1], rows[k]
    return a + (t - ta) / (tb - ta) * (b - a)


def _trajectory(poses: Sequence[tuple[float, np.ndarray, np.ndarray]],
                grippers: Sequence[tuple[float, float]]) -> ArmTrajectory:
    """Merge a pose schedule and a gripper schedule into waypoints at the union of their times."""
    pose_track = ArmTrajectory(tuple(
        Waypoint(t, _tup3(np.asarray(p, dtype=np.float64)), _tup4(q), 0.0) for t, p, q in poses))
    times = sorted({round(t, 9) for t, _, _ in poses} | {round(t, 9) for t, _ in grippers})
    waypoints = []
    for t in times:
        pos, quat, _ = pose_track.at(t)
        waypoints.append(Waypoint(t, _tup3(pos), _tup4(quat), _interp(grippers, t)))
    return ArmTrajectory(tuple(waypoints))


def transfer_cube_plan(world: World, params: PlanParams | None = None) -> Plan:
    """Right arm grasps the cube, lifts it to the meeting point and hands it over to the left."""
    p = params or PlanParams()
    left_p, left_q = world.tcp("left")
    right_p, right_q = world.tcp("right")
    box, _ = world.body_pose("box")
    pick_q = geo.quat_mul(right_q, geo.quat_from_axis_angle((0, 1, 0), -60))
    meet_left_q = geo.quat_from_axis_angle((1, 0, 0), 90)
    level_q = np.array([1.0, 0.0, 0.0, 0.0])
    meet = np.array([0.0, 0.5, 0.25 + p.meet_height])
    grasp = box + np.array(p.grasp_offset)
    left = _trajectory(
        [(0.0, left_p, left_q), (2.0, meet + _v(-0.1, 0, -0.02), meet_left_q),
         (5.2, meet + _v(0.02, 0, -0.02), meet_left_q),
         (6.2, meet + _v(0.02, 0, -0.02), meet_left_q),
         (7.2, meet + _v(-0.1, 0, -0.02), level_q), (8.0, meet + _v(-0.1, 0, -0.02), level_q)],
        [(0.0, 0.0), (2.0, 1.0), (5.2, 1.0), (6.2, 0.0 if p.receive_close else 1.0)],
    )
    close_start = 2.6 + p.close_shift
    right = _trajectory(
        [(0.0, right_p, right_q), (1.8, grasp + _v(0, 0, 0.08), pick_q),
         (2.6, grasp + _v(0, 0, -0.015), pick_q), (3.4, grasp + _v(0, 0, -0.015), pick_q),
         (4.0, meet + _v(0.05, 0, 0), pick_q), (4.4, meet, pick_q), (5.2, meet, pick_q),
         (6.2, meet, pick_q), (7.2, meet + _v(0.1, 0, 0), pick_q),
         (8.0, meet + _v(0.1, 0, 0), pick_q)],
        [(0.0, 0.0), (min(1.8, close_start - 0.01), 1.0), (close_start, 1.0),
         (close_start + 0.8, 0.0), (5.2, 0.0), (6.2, 1.0)],
    )
    return Plan(left=left, right=right)


def insertion_plan(world: World, params: PlanParams | None = None) -> Plan:
    """Right arm grasps the peg, left arm the socket; they meet and the peg slides in."""
    p = params or PlanParams()
    left_p, left_q = world.tcp("left")
    right_p, right_q = world.tcp("right")
    peg, _ = world.body_pose("peg")
    socket, _ = world.body_pose("socket")
    pick_right = geo.quat_from_axis_angle((0, 1, 0), -60)
    pick_left = geo.quat_from_axis_angle((0, 1, 0), 60)
    meet = np.array([0.0, 0.5, 0.15 + p.meet_height])
    lift = np.array([0.0, 0.0, 0.00715])
    # The scripted meeting point leaves the peg's tip level with the pin's end; push 2 cm further.
    push = np.array([0.03, 0.0, 0.0]) + lift
    grasp = peg + np.array(p.grasp_offset)
    left = _trajectory(
        [(0.0, left_p, left_q), (2.4, socket + _v(0, 0, 0.08), pick_left),
         (3.4, socket + _v(0, 0, -0.03), pick_left), (4.4, socket + _v(0, 0, -0.03), pick_left),
         (5.7, meet + _v(-0.1, 0, 0), pick_left), (6.8, meet + _v(-0.05, 0, 0), pick_left),
         (7.6, meet + _v(-0.045, 0, 0), pick_left), (8.0, meet + _v(-0.045, 0, 0), pick_left)],
        [(0.0, 0.0), (2.4, 1.0), (3.4, 1.0), (4.4, 0.0)],
    )
    close_start = 3.4 + p.close_shift
    right = _trajectory(
        [(0.0, right_p, right_q), (2.4, grasp + _v(0, 0, 0.08), pick_right),
         (3.4, grasp + _v(0, 0, -0.03), pick_right), (4.4, grasp + _v(0, 0, -0.03), pick_right),
         (5.7, meet + _v(0.1, 0, 0) + lift, pick_right),
         (6.8, meet + _v(0.05, 0, 0) + lift, pick_right),
         (7.6, meet + push, pick_right), (8.0, meet + push, pick_right)],
        [(0.0, 0.0), (min(2.4, close_start - 0.01), 1.0), (close_start, 1.0),
         (close_start + 1.0, 0.0)],
    )
    return Plan(left=left, right=right)


def scripted_plan(world: World, params: PlanParams | None = None) -> Plan:
    """The scripted plan of the world's task from its current (reset) state."""
    if world.scene.task == "transfer_cube":
        return transfer_cube_plan(world, params)
    return insertion_plan(world, params)


def swap_arms(plan: Plan) -> Plan:
    """The same waypoints executed by the other arm (a wrong-arm plan)."""
    return replace(plan, left=plan.right, right=plan.left, name="wrong_arm")
