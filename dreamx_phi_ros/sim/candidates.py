"""Candidate plans with simulated ground truth, for the plan scorer and its evaluation.

From the start state of a seed's episode (its state at ``start_time`` under the scripted plan), K
candidate plans are simulated, each from exactly that state: the nominal plan and perturbations
(wrong grasp offset, early or late gripper close, the other arm, a different meeting height, a
plan that stops short, a receiving gripper that never closes). Each candidate keeps its plan at the
model's frame period up to the end of the episode, the frames the cameras really see at those
times, its success flag and the object's final pose. The storage scheme (one bag) is described in
``docs/sim.md`` and in :func:`write_candidates`.

A candidate built for a start time after 0 fades from the nominal plan into the perturbed one over
``blend`` seconds, so the commanded pose never jumps at the start state.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from dreamx_phi_ros.sim import messages as msgs
from dreamx_phi_ros.sim.bag import BagWriter
from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.episode import command, observe, seconds_to_ns
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.policies import Plan, PlanParams, scripted_plan, swap_arms
from dreamx_phi_ros.sim.record import ROSBAGS, config_json
from dreamx_phi_ros.sim.render import SceneRenderer
from dreamx_phi_ros.sim.scene import load_scene
from dreamx_phi_ros.sim.tasks import Outcome, outcome
from dreamx_phi_ros.sim.topics import (
    T_COMPRESSED,
    T_POSE,
    T_STRING,
    WORLD,
    observation_topics,
    optical_frame,
    plan_messages,
    plan_topics,
    step_messages,
)
from dreamx_phi_ros.sim.world import World

KINDS: dict[str, str] = {
    "nominal": "the scripted plan",
    "grasp_offset": "the grasp point shifted 4-6 cm along x (the fingers miss the object)",
    "early_close": "the picking gripper closes early, before it is around the object",
    "late_close": "the picking gripper closes 0.9-1.0 s late, while the arm already lifts",
    "wrong_arm": "the arms swap their trajectories (the other arm does the picking)",
    "high_meet": "the arms meet 5-8 cm higher (a different handover / insertion height)",
    "stop_short": "the plan stops part-way (both arms freeze before the task is done)",
    "no_receive": "transfer cube: the left gripper never closes at the handover",
}
DEFAULT_KINDS: dict[str, tuple[str, ...]] = {
    "transfer_cube": ("nominal", "grasp_offset", "early_close", "wrong_arm", "high_meet",
                      "stop_short", "no_receive", "late_close"),
    "insertion": ("nominal", "grasp_offset", "early_close", "wrong_arm", "high_meet",
                  "stop_short", "late_close"),
}
PREFIX = "candidates"
Params = dict[str, float | bool | list[float]]


@dataclass(frozen=True, kw_only=True, slots=True)
class CandidateConfig:
    """Which candidates, from when."""

    kinds: tuple[str, ...] | None = None
    """Candidate kinds in order (see KINDS); None: every kind that applies to the task."""
    start_time: float = 0.0
    """Seconds into the seed's scripted episode where the candidates start."""
    blend: float = 0.5
    """Seconds over which a candidate fades in from the nominal plan (start_time > 0 only)."""

    def __post_init__(self) -> None:
        if self.kinds is not None:
            if not self.kinds:
                raise SimError("kinds=() is not valid; expected at least one candidate kind")
            for kind in self.kinds:
                if kind not in KINDS:
                    raise SimError(f"kinds has {kind!r}; expected names from {sorted(KINDS)}")
        if not (math.isfinite(self.start_time) and self.start_time >= 0.0):
            raise SimError(f"start_time={self.start_time} is not valid; expected a finite "
                           ">= 0 s")
        if not (math.isfinite(self.blend) and self.blend > 0.0):
            raise SimError(f"blend={self.blend} is not valid; expected a finite > 0 s")

    def kinds_for(self, task: str) -> tuple[str, ...]:
        kinds = self.kinds or DEFAULT_KINDS[task]
        if task != "transfer_cube" and "no_receive" in kinds:
            raise SimError("kind 'no_receive' only applies to task 'transfer_cube'")
        return kinds


@dataclass(frozen=True, slots=True)
class CandidateResult:
    """One simulated candidate: its id, kind, parameters, plan samples and outcome."""

    id: str
    kind: str
    params: Params
    poses: np.ndarray
    """(2, N, 4, 4) planned TCP poses at start + k * period."""
    grippers: np.ndarray
    """(2, N) planned openings."""
    outcome: Outcome

    def summary(self) -> dict[str, object]:
        return {"id": self.id, "kind": self.kind, "params": self.params,
                "success": self.outcome.success, "stage": self.outcome.stage,
                "object_pos": list(self.outcome.object_pos),
                "object_quat_xyzw": list(self.outcome.object_quat_xyzw)}


def build_plan(world: World, kind: str, rng: np.random.Generator) -> tuple[Plan, Params]:
    """The plan of candidate ``kind`` (magnitudes drawn from ``rng``) from the reset world."""
    params: Params = {}
    if kind in ("nominal", "wrong_arm", "stop_short"):
        plan = scripted_plan(world)
        if kind == "wrong_arm":
            plan = swap_arms(plan)
        if kind == "stop_short":
            lo, hi = (2.0, 4.5) if world.scene.task == "transfer_cube" else (3.0, 6.0)
            stop = float(rng.uniform(lo, hi))
            plan = replace(plan, stop_at=stop)
            params["stop_at"] = stop
        return replace(plan, name=kind), params
    if kind == "grasp_offset":
        dx = float(rng.uniform(0.04, 0.06) * rng.choice([-1.0, 1.0]))
        p = PlanParams(grasp_offset=(dx, 0.0, 0.0))
        params["grasp_offset"] = [dx, 0.0, 0.0]
    elif kind == "early_close":
        # Closed before the descent: the gripper ramps shut over 0.8 s (cube), 1.0 s (peg).
        lo, hi = (1.0, 1.2) if world.scene.task == "transfer_cube" else (1.8, 2.0)
        shift = float(-rng.uniform(lo, hi))
        p = PlanParams(close_shift=shift)
        params["close_shift"] = shift
    elif kind == "late_close":
        shift = float(rng.uniform(0.9, 1.0))
        p = PlanParams(close_shift=shift)
        params["close_shift"] = shift
    elif kind == "high_meet":
        dz = float(rng.uniform(0.05, 0.08))
        p = PlanParams(meet_height=dz)
        params["meet_height"] = dz
    elif kind == "no_receive":
        p = PlanParams(receive_close=False)
        params["receive_close"] = False
    else:
        raise SimError(f"unknown candidate kind {kind!r}; expected one of {sorted(KINDS)}")
    return replace(scripted_plan(world, p), name=kind), params


def _check_period(scene: SceneConfig, record: RecordConfig) -> int:
    ratio = record.plan_period / scene.control_period
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise SimError(
            f"plan_period={record.plan_period} is not a multiple of control_period="
            f"{scene.control_period}; candidates render one frame per planned pose"
        )
    return round(ratio)


def write_candidates(out: Path, seed: int, scene: SceneConfig, render: RenderConfig,
                     record: RecordConfig, bag: BagConfig,
                     candidates: CandidateConfig) -> list[CandidateResult]:
    """Simulate the candidates of ``seed`` and write them, with the start observation, to ``out``.

    Bag layout (absolute topics; ``cNN`` = candidate index, zero-padded):

    - the start observation on the ordinary observation topics (one message each, stamp = start);
    - ``/candidates/index`` (String, JSON): task, seed, start and period in ns, and per candidate
      its id, kind, parameters, success, stage and final object pose;
    - ``/candidates/cNN/plan/left``, ``/plan/right`` (PoseArray), ``/plan/gripper``
      (JointTrajectory): the candidate's plan from the start to the episode end, one pose per
      period, header stamp = start;
    - ``/candidates/cNN/CAM/image/compressed`` (CompressedImage jpeg): the frame the camera
      really sees at each planned pose's time (stamp = start + k * period; frame 0 = the start);
    - ``/candidates/cNN/object_pose`` (PoseStamped): the object's final pose, stamped at the end;
    - ``/candidates/cNN/outcome`` (String, JSON): the candidate's entry of the index, at the end.
    """
    kinds = candidates.kinds_for(scene.task)
    every = _check_period(scene, record)
    start_step = round(candidates.start_time / scene.control_period)
    if start_step >= scene.steps:
        raise SimError(
            f"start_time={candidates.start_time} is not before the episode end "
            f"({scene.episode_duration} s)"
        )
    if abs(candidates.start_time / scene.control_period - start_step) > 1e-6:
        raise SimError(
            f"start_time={candidates.start_time} is not a multiple of control_period="
            f"{scene.control_period} s; expected a start on the control grid"
        )
    if (scene.steps - start_step) % every:
        raise SimError(
            f"start_time={candidates.start_time} is not a multiple of plan_period="
            f"{record.plan_period} s before the episode end ({scene.episode_duration} s): the "
            "candidates' last frame would come before the end, where success is decided"
        )
    world = World(load_scene(scene, seed), scene)
    world.reset(seed)
    nominal = scripted_plan(world)
    rng = np.random.default_rng([seed, 1])
    plans = []
    for kind in kinds:
        plan, params = build_plan(world, kind, rng)
        if start_step > 0:
            t0 = start_step * scene.control_period
            plan = replace(plan, blend_from=nominal, blend_window=(t0, t0 + candidates.blend))
        plans.append((kind, plan, params))
    # Start state: the scripted episode up to start_step.
    for i in range(start_step):
        command(world, nominal, (i + 1) * scene.control_period)
        world.step()
    start_state = world.get_state()
    start_ns = seconds_to_ns(start_step * scene.control_period)
    period_ns = seconds_to_ns(record.plan_period)
    count = (scene.steps - start_step) // every + 1
    obs_topics = observation_topics(render, bag)
    frame_render = replace(render, depth=False, mask=False)
    metadata = {"dreamx.task": scene.task, "dreamx.variant": scene.variant,
                "dreamx.seed": str(seed), "dreamx.kind": "candidates",
                "dreamx.config": config_json(scene, render, record, bag)}
    results: list[CandidateResult] = []
    with BagWriter(out, bag.storage, metadata,
                   compress=bag.mcap_compression == "zstd") as writer:
        with SceneRenderer(world, render) as renderer:
            step = observe(world, renderer, nominal, record, scene.instruction, start_ns)
            for topic, msg in step_messages(step, bag, ROSBAGS):
                writer.write(topic, obs_topics[topic], start_ns, msg)
        with SceneRenderer(world, frame_render) as renderer:
            for index, (kind, plan, params) in enumerate(plans):
                cid = f"c{index:02d}"
                world.set_state(start_state, start_step)
                t0 = start_step * scene.control_period
                poses, grippers = plan.sample(t0, record.plan_period, count)
                prefix = f"{PREFIX}/{cid}/"
                types = plan_topics(prefix)
                for topic, msg in plan_messages(poses, grippers, start_ns, period_ns, ROSBAGS,
                                                prefix):
                    writer.write(topic, types[topic], start_ns, msg)
                for stamp, frames in _rollout(world, plan, renderer, scene, start_step, every,
                                              start_ns):
                    for cam, rgb in frames.items():
                        writer.write(f"{prefix}{cam}/image/compressed", T_COMPRESSED, stamp,
                                     msgs.compressed(rgb, stamp, optical_frame(cam), ROSBAGS,
                                                     jpeg_quality=bag.jpeg_quality))
                result = CandidateResult(id=cid, kind=kind, params=params, poses=poses,
                                         grippers=grippers, outcome=outcome(world))
                end_ns = seconds_to_ns(scene.steps * scene.control_period)
                o = result.outcome
                writer.write(f"{prefix}object_pose", T_POSE, end_ns, msgs.pose_stamped(
                    np.array(o.object_pos), np.array(o.object_quat_xyzw), end_ns, WORLD, ROSBAGS))
                writer.write(f"{prefix}outcome", T_STRING, end_ns,
                             msgs.json_string(result.summary(), ROSBAGS))
                results.append(result)
        index_doc = {"task": scene.task, "variant": scene.variant, "seed": seed,
                     "start_ns": start_ns, "period_ns": period_ns, "frames": count,
                     "cameras": list(render.cameras),
                     "candidates": [r.summary() for r in results],
                     "candidate_config": asdict(candidates)}
        writer.write(f"{PREFIX}/index", T_STRING, start_ns,
                     msgs.json_string(index_doc, ROSBAGS))
        writer.metadata["dreamx.candidates"] = json.dumps(
            [{"id": r.id, "kind": r.kind, "success": r.outcome.success} for r in results],
            sort_keys=True)
    return results


Frames = dict[str, np.ndarray]


def _rollout(world: World, plan: Plan, renderer: SceneRenderer, scene: SceneConfig,
             start_step: int, every: int, start_ns: int) -> Iterator[tuple[int, Frames]]:
    """Run ``plan`` from ``start_step`` to the end, yielding (stamp, {camera: rgb}) per period."""
    dt = scene.control_period
    for i in range(start_step, scene.steps + 1):
        if (i - start_step) % every == 0:
            frames: Frames = {cam: renderer.render(cam).rgb
                                         for cam in renderer.config.cameras}
            yield start_ns + seconds_to_ns((i - start_step) * dt), frames
        if i == scene.steps:
            break
        command(world, plan, (i + 1) * dt)
        world.step()
