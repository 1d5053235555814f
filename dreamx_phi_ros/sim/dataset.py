"""Training data for the world model: episodes of both tasks under scripted and perturbed plans.

A scripted task's motion is predictable from the scene alone, so a model trained only on scripted
episodes can ignore its action input. This module records, per seed, one episode whose plan is
drawn from a mix of plan kinds (``PLAN_KINDS``):

- ``scripted``: the task's scripted plan;
- the candidate generator's perturbations (:func:`dreamx_phi_ros.sim.candidates.build_plan`):
  ``grasp_offset``, ``early_close``, ``late_close``, ``wrong_arm``, ``high_meet``,
  ``stop_short``, ``no_receive`` (transfer cube only);
- ``waypoint_noise``: every waypoint of the scripted plan after t = 0 moved by a random offset
  (each axis uniform in +-``waypoint_noise_m``);
- ``idle_left`` / ``idle_right``: the scripted plan with one arm holding its start pose, gripper
  closed;
- ``random_motion``: both arms move through random waypoints inside a safe box above the table
  on their own side (no arm crosses x = 0 by more than 5 cm, the TCP stays >= 8 cm above the
  table), with random gripper openings.

With ``switch_time`` set, a perturbed plan takes over mid-episode instead of from t = 0: the arms
follow the scripted plan up to a time drawn uniformly from ``switch_time`` and then fade into the
perturbed plan over ``switch_blend`` seconds, exactly as the candidate generator builds a candidate
from its start time (:mod:`dreamx_phi_ros.sim.candidates`). Those are the plans the scorer and
``dreamx-phi eval`` ask the model about: a scene in its usual state, then an unusual plan. Such
bags are named with a ``_switched`` suffix and record the drawn time as ``switch_time``.

Everything is drawn from ``numpy.random.default_rng([seed, 2])``, so a seed always gives the same
episode. Bags are named ``<task>_<variant>_seed<NNNNN>_<kind>`` and written atomically by the
simulator's bag writer; :func:`record_dataset` skips every bag that exists already, so an
interrupted run resumes where it stopped. Train and held-out seeds are disjoint ranges
(``TRAIN_SEEDS``, ``HELD_OUT_SEEDS``): training never sees a held-out start state.
"""

from __future__ import annotations

import fcntl
import json
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from dreamx_phi_ros.sim import geometry as geo
from dreamx_phi_ros.sim.bag import write_json_atomic
from dreamx_phi_ros.sim.candidates import build_plan
from dreamx_phi_ros.sim.config import (
    TASKS,
    VARIANTS,
    BagConfig,
    RecordConfig,
    RenderConfig,
    SceneConfig,
    Task,
    Variant,
)
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.policies import ArmTrajectory, Plan, Waypoint, scripted_plan
from dreamx_phi_ros.sim.record import config_json, write_episode_bag
from dreamx_phi_ros.sim.scene import load_scene
from dreamx_phi_ros.sim.world import World

PLAN_KINDS: tuple[str, ...] = (
    "scripted", "grasp_offset", "early_close", "late_close", "wrong_arm", "high_meet",
    "stop_short", "no_receive", "waypoint_noise", "idle_left", "idle_right", "random_motion",
)
CANDIDATE_KINDS = ("grasp_offset", "early_close", "late_close", "wrong_arm", "high_meet",
                   "stop_short", "no_receive")
DEFAULT_WEIGHTS: dict[str, float] = {
    "scripted": 0.25, "grasp_offset": 0.06, "early_close": 0.05, "late_close": 0.05,
    "wrong_arm": 0.06, "high_meet": 0.05, "stop_short": 0.06, "no_receive": 0.04,
    "waypoint_noise": 0.18, "idle_left": 0.05, "idle_right": 0.05, "random_motion": 0.10,
}
TRAIN_SEEDS = range(10_000, 90_000)
"""Seeds of training episodes."""
HELD_OUT_SEEDS = range(90_000, 100_000)
"""Seeds reserved for evaluation; never recorded into a training set."""
TABLE_Z = 0.0
SAFE_BOX = {"left": ((-0.25, 0.05), (0.38, 0.65), (0.08, 0.32)),
            "right": ((-0.05, 0.25), (0.38, 0.65), (0.08, 0.32))}
"""Per arm (x, y, z) ranges of random-motion waypoints (metres, world frame)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class DatasetConfig:
    """Which episodes to record: tasks x variants x seeds, and the plan-kind mix."""

    tasks: tuple[Task, ...] = TASKS
    variants: tuple[Variant, ...] = VARIANTS
    first_seed: int = TRAIN_SEEDS.start
    episodes: int = 100
    """Seeds per (task, variant) pair: seeds first_seed .. first_seed + episodes - 1."""
    weights: tuple[tuple[str, float], ...] = tuple(DEFAULT_WEIGHTS.items())
    """(plan kind, probability weight) pairs; normalised over the kinds that apply to a task."""
    waypoint_noise_m: float = 0.04
    """Half-width of the uniform offset per axis of ``waypoint_noise`` plans."""
    held_out: bool = False
    """True: the seeds must lie in HELD_OUT_SEEDS; False: in TRAIN_SEEDS."""
    episode_duration: float = 8.0
    """Simulated seconds per episode (the scripted plans finish at 8 s)."""
    switch_time: tuple[float, float] | None = None
    """(lo, hi) seconds: perturbed plans take over from the scripted plan at a time drawn
    uniformly in [lo, hi]; None: they run from t = 0."""
    switch_blend: float = 0.5
    """Seconds over which a switched plan fades in (the candidate generator's default)."""
    every_kind: bool = False
    """True: each seed is recorded once under every kind of positive weight that applies to the
    task, instead of under one drawn kind. The episodes of a seed then share their scene and
    start, and (for the gripper kinds) their poses: paired plans for the trainer."""

    def __post_init__(self) -> None:
        if not self.tasks:
            raise SimError("DatasetConfig.tasks=() is not valid; expected at least one task")
        for t in self.tasks:
            if t not in TASKS:
                raise SimError(f"DatasetConfig.tasks has {t!r}; expected names from {list(TASKS)}")
        for v in self.variants:
            if v not in VARIANTS:
                raise SimError(
                    f"DatasetConfig.variants has {v!r}; expected names from {list(VARIANTS)}")
        if not self.variants:
            raise SimError("DatasetConfig.variants=() is not valid; expected at least one variant")
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise SimError(f"DatasetConfig.episodes={self.episodes!r}; expected an int >= 1")
        seeds = HELD_OUT_SEEDS if self.held_out else TRAIN_SEEDS
        last = self.first_seed + self.episodes - 1
        if self.first_seed not in seeds or last not in seeds:
            name = "HELD_OUT_SEEDS" if self.held_out else "TRAIN_SEEDS"
            raise SimError(
                f"DatasetConfig seeds {self.first_seed}..{last} are not inside {name} "
                f"[{seeds.start}, {seeds.stop}); held-out and training seeds must not mix"
            )
        for kind, w in self.weights:
            if kind not in PLAN_KINDS:
                raise SimError(f"DatasetConfig.weights has kind {kind!r}; expected one of "
                               f"{list(PLAN_KINDS)}")
            if not w >= 0:
                raise SimError(f"DatasetConfig.weights[{kind!r}]={w}; expected a weight >= 0")
        if not sum(w for _, w in self.weights) > 0:
            raise SimError("DatasetConfig.weights sum to 0; expected a positive total")
        if not 0 < self.episode_duration <= 60:
            raise SimError(
                f"DatasetConfig.episode_duration={self.episode_duration}; expected (0, 60] s")
        if not 0 < self.waypoint_noise_m <= 0.1:
            raise SimError(
                f"DatasetConfig.waypoint_noise_m={self.waypoint_noise_m}; expected (0, 0.1] m")
        if self.switch_time is not None:
            lo, hi = self.switch_time
            if not 0 <= lo <= hi < self.episode_duration:
                raise SimError(
                    f"DatasetConfig.switch_time={self.switch_time}; expected 0 <= lo <= hi < "
                    f"episode_duration ({self.episode_duration} s)")
        if not self.switch_blend > 0:
            raise SimError(f"DatasetConfig.switch_blend={self.switch_blend}; expected > 0 s")

    def kind_for(self, task: str, seed: int) -> str:
        """The plan kind of ``seed`` (deterministic)."""
        kinds = [(k, w) for k, w in self.weights
                 if not (k == "no_receive" and task != "transfer_cube")]
        total = sum(w for _, w in kinds)
        rng = np.random.default_rng([seed, 3, TASKS.index(task)])
        u = rng.uniform(0.0, total)
        acc = 0.0
        for k, w in kinds:
            acc += w
            if u < acc:
                return k
        return kinds[-1][0]

    def kinds_for(self, task: str, seed: int) -> tuple[str, ...]:
        """The plan kinds recorded for ``seed``: the drawn one, or with ``every_kind`` all of
        positive weight that apply to ``task``, in the order of ``weights``."""
        if not self.every_kind:
            return (self.kind_for(task, seed),)
        return tuple(k for k, w in self.weights
                     if w > 0 and not (k == "no_receive" and task != "transfer_cube"))


def _idle(traj: ArmTrajectory) -> ArmTrajectory:
    w = traj.waypoints[0]
    return ArmTrajectory((Waypoint(0.0, w.pos, w.quat, 0.0),))


def _noisy(traj: ArmTrajectory, rng: np.random.Generator, half_width: float) -> ArmTrajectory:
    out = [traj.waypoints[0]]
    for w in traj.waypoints[1:]:
        d = rng.uniform(-half_width, half_width, 3)
        pos = np.array(w.pos) + d
        pos[2] = max(pos[2], TABLE_Z + 0.02)
        out.append(replace(w, pos=(float(pos[0]), float(pos[1]), float(pos[2]))))
    return ArmTrajectory(tuple(out))


def _random_motion(traj: ArmTrajectory, arm: str, rng: np.random.Generator,
                   duration: float) -> ArmTrajectory:
    start = traj.waypoints[0]
    (x0, x1), (y0, y1), (z0, z1) = SAFE_BOX[arm]
    count = int(rng.integers(3, 6))
    times = np.sort(rng.uniform(min(0.8, duration / 4), duration, count))
    times = np.maximum.accumulate(times + np.arange(count) * 1e-3)
    wps = [replace(start, t=0.0, gripper=0.0)]
    for t in times:
        pos = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)), float(rng.uniform(z0, z1)))
        axis = rng.normal(size=3)
        tilt = geo.quat_from_axis_angle(tuple(axis / np.linalg.norm(axis)),
                                        float(rng.uniform(-35, 35)))
        quat = geo.quat_mul(np.array(start.quat), tilt)
        wps.append(Waypoint(float(t), pos, (float(quat[0]), float(quat[1]), float(quat[2]),
                                            float(quat[3])), float(rng.choice([0.0, 1.0]))))
    return ArmTrajectory(tuple(wps))


def make_plan(world: World, kind: str, seed: int, config: DatasetConfig) -> tuple[Plan, dict]:
    """The plan of ``kind`` for the freshly reset ``world`` of ``seed``, with its parameters.

    With ``config.switch_time`` set, a perturbed plan starts as the scripted plan and fades into
    the perturbed one from a time drawn from its own generator (so the perturbation's magnitudes
    are the same as without the switch); ``params["switch_time"]`` records it.
    """
    plan, params = _perturbed_plan(world, kind, seed, config)
    if config.switch_time is None or kind == "scripted":
        return plan, params
    lo, hi = config.switch_time
    t0 = float(np.random.default_rng([seed, 4]).uniform(lo, hi))
    plan = replace(plan, blend_from=scripted_plan(world),
                   blend_window=(t0, t0 + config.switch_blend))
    return plan, {**params, "switch_time": t0}


def _perturbed_plan(world: World, kind: str, seed: int,
                    config: DatasetConfig) -> tuple[Plan, dict]:
    rng = np.random.default_rng([seed, 2])
    if kind in CANDIDATE_KINDS:
        plan, params = build_plan(world, kind, rng)
        return replace(plan, name=kind), dict(params)
    base = scripted_plan(world)
    if kind == "scripted":
        return replace(base, name=kind), {}
    if kind == "waypoint_noise":
        return replace(base, left=_noisy(base.left, rng, config.waypoint_noise_m),
                       right=_noisy(base.right, rng, config.waypoint_noise_m), name=kind), {
            "half_width_m": config.waypoint_noise_m}
    if kind == "idle_left":
        return replace(base, left=_idle(base.left), name=kind), {}
    if kind == "idle_right":
        return replace(base, right=_idle(base.right), name=kind), {}
    if kind == "random_motion":
        d = world.config.episode_duration
        return replace(base, left=_random_motion(base.left, "left", rng, d),
                       right=_random_motion(base.right, "right", rng, d), name=kind), {}
    raise SimError(f"unknown plan kind {kind!r}; expected one of {list(PLAN_KINDS)}")


def episode_name(task: str, variant: str, seed: int, kind: str, switched: bool = False) -> str:
    """``<task>_<variant>_seed<NNNNN>_<kind>``, plus ``_switched`` for a mid-episode switch."""
    suffix = "_switched" if switched and kind != "scripted" else ""
    return f"{task}_{variant}_seed{seed:05d}_{kind}{suffix}"


@dataclass(frozen=True, slots=True)
class DatasetEpisode:
    path: Path
    task: str
    variant: str
    seed: int
    kind: str
    success: bool | None
    """None when the bag existed already (skipped)."""
    seconds: float


EPISODE_SETTINGS_KEY = "dreamx.episode_settings"
"""The bag custom-data key of :func:`episode_settings`."""


def episode_settings(config: DatasetConfig) -> str:
    """What shapes an episode beyond its bag's name (task, variant, seed, kind), as JSON: a bag of
    that name recorded with other settings is another episode."""
    return json.dumps({"episode_duration": config.episode_duration,
                       "waypoint_noise_m": config.waypoint_noise_m,
                       "switch_time": config.switch_time, "switch_blend": config.switch_blend,
                       "weights": [list(w) for w in config.weights],
                       "every_kind": config.every_kind}, sort_keys=True)


def recorded_settings(bag: Path) -> str | None:
    """The :func:`episode_settings` a dataset bag records; None for a bag that records none (an
    older recorder's)."""
    import yaml

    try:
        info = yaml.safe_load((bag / "metadata.yaml").read_text(encoding="utf-8"))
        custom = info["rosbag2_bagfile_information"].get("custom_data") or {}
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as error:
        raise SimError(f"{bag}: not a readable rosbag2 bag ({error}); delete it to record it "
                       "again") from error
    value = custom.get(EPISODE_SETTINGS_KEY)
    return None if value is None else str(value)


def planned_episodes(config: DatasetConfig) -> Iterator[tuple[str, str, int, str]]:
    """(task, variant, seed, kind) of every episode, interleaved so a partial run is balanced."""
    for i in range(config.episodes):
        seed = config.first_seed + i
        for task in config.tasks:
            for variant in config.variants:
                for kind in config.kinds_for(task, seed):
                    yield task, variant, seed, kind


def record_one(out: Path, task: Task, variant: Variant, seed: int, kind: str,
               config: DatasetConfig, render: RenderConfig, record: RecordConfig,
               bag: BagConfig) -> bool:
    """Record one episode of ``kind`` into the bag ``out``; returns its success flag."""
    scene = SceneConfig(task=task, variant=variant, episode_duration=config.episode_duration)
    world = World(load_scene(scene, seed), scene)
    world.reset(seed)
    plan, params = make_plan(world, kind, seed, config)
    metadata = {"dreamx.task": task, "dreamx.variant": variant, "dreamx.seed": str(seed),
                "dreamx.plan_kind": kind, "dreamx.plan_params": json.dumps(params, sort_keys=True),
                "dreamx.config": config_json(scene, render, record, bag),
                EPISODE_SETTINGS_KEY: episode_settings(config)}
    return write_episode_bag(out, world, plan, scene, render, record, bag, metadata).success


def record_dataset(out: Path, config: DatasetConfig, render: RenderConfig,
                   record: RecordConfig, bag: BagConfig, *,
                   show_progress: bool = True) -> list[DatasetEpisode]:
    """Record every planned episode into ``out`` (one bag each), skipping bags that exist; a bag
    that exists with other :func:`episode_settings` is refused (an older bag that records none is
    taken as it is)."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    manifest = out / "dataset.json"
    settings = json.loads(json.dumps({"render": asdict(render), "record": asdict(record),
                                      "bag": asdict(bag)}))
    # Recorders of disjoint seed ranges may share a folder: the manifest's read-modify-write is
    # done under an exclusive lock so that no run's entry is lost.
    with open(out / ".dataset.json.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        previous = (json.loads(manifest.read_text(encoding="utf-8")) if manifest.exists()
                    else {"settings": settings, "runs": []})
        if previous.get("settings") != settings:
            raise SimError(
                f"{out} holds episodes recorded with other settings ({manifest}); use a new "
                f"folder or the same --cameras/--height/--width/--record-every options"
            )
        runs = previous.get("runs", [])
        write_json_atomic(manifest, {"settings": settings, "runs": [*runs, asdict(config)]})
    done: list[DatasetEpisode] = []
    jobs = list(planned_episodes(config))
    for task, variant, seed, kind in tqdm(jobs, desc="sim dataset", unit="episode",
                                          disable=not show_progress):
        path = out / episode_name(task, variant, seed, kind, config.switch_time is not None)
        started = time.perf_counter()
        if path.exists():
            recorded = recorded_settings(path)
            if recorded is not None and recorded != episode_settings(config):
                raise SimError(
                    f"{path} exists, recorded with other episode settings ({recorded}); this run "
                    f"asks for {episode_settings(config)}: use a new --out folder")
            done.append(DatasetEpisode(path, task, variant, seed, kind, None, 0.0))
            continue
        ok = record_one(path, task, variant, seed, kind, config,
                        render, record, bag)
        done.append(DatasetEpisode(path, task, variant, seed, kind, ok,
                                   time.perf_counter() - started))
    return done
