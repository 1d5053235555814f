"""Record scripted demonstrations into rosbag2 bags, one bag per episode.

The bag's ``custom_data`` (in ``metadata.yaml`` and the MCAP metadata record) holds ``dreamx.task``,
``dreamx.variant``, ``dreamx.seed``, ``dreamx.success``, ``dreamx.stage`` and
``dreamx.config`` (the JSON of every config), so a reader knows what an episode is and whether it
succeeded without replaying it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from dreamx_phi_ros.sim.bag import BagWriter
from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.episode import run_episode
from dreamx_phi_ros.sim.messages import Flavour
from dreamx_phi_ros.sim.policies import Plan, scripted_plan
from dreamx_phi_ros.sim.render import SceneRenderer
from dreamx_phi_ros.sim.scene import load_scene
from dreamx_phi_ros.sim.tasks import outcome
from dreamx_phi_ros.sim.topics import observation_topics, step_messages
from dreamx_phi_ros.sim.world import World

ROSBAGS: Flavour = "rosbags"


@dataclass(frozen=True, slots=True)
class EpisodeSummary:
    path: Path
    seed: int
    success: bool
    stage: int
    steps: int
    """Recorded steps."""
    messages: int
    duration_s: float
    """Simulated seconds."""


def config_json(scene: SceneConfig, render: RenderConfig, record: RecordConfig,
                bag: BagConfig) -> str:
    return json.dumps({"scene": asdict(scene), "render": asdict(render),
                       "record": asdict(record), "bag": asdict(bag)}, sort_keys=True)


@dataclass(frozen=True, slots=True)
class BagResult:
    """What `write_episode_bag` recorded."""

    success: bool
    stage: int
    steps: int
    messages: int


def write_episode_bag(out: Path, world: World, plan: Plan, scene: SceneConfig,
                      render: RenderConfig, record: RecordConfig, bag: BagConfig,
                      metadata: dict[str, str]) -> BagResult:
    """Run ``plan`` in ``world`` (already reset) and write every recorded step to the bag ``out``.

    ``metadata`` becomes the bag's custom data; ``dreamx.success`` and ``dreamx.stage`` (the task
    outcome after the last step) are added to it.
    """
    topics = observation_topics(render, bag)
    steps = 0
    with SceneRenderer(world, render) as renderer, BagWriter(
            out, bag.storage, metadata, compress=bag.mcap_compression == "zstd") as writer:
        for step in run_episode(world, plan, renderer, scene, record):
            for topic, msg in step_messages(step, bag, ROSBAGS):
                writer.write(topic, topics[topic], step.stamp_ns, msg)
            steps += 1
        result = outcome(world)
        writer.metadata["dreamx.success"] = str(result.success).lower()
        writer.metadata["dreamx.stage"] = str(result.stage)
    return BagResult(success=result.success, stage=result.stage, steps=steps,
                     messages=writer.messages)


def record_episode(out: Path, seed: int, scene: SceneConfig, render: RenderConfig,
                   record: RecordConfig, bag: BagConfig) -> EpisodeSummary:
    """Simulate the scripted plan from ``seed`` and write every recorded step to the bag ``out``."""
    world = World(load_scene(scene, seed), scene)
    world.reset(seed)
    metadata = {"dreamx.task": scene.task, "dreamx.variant": scene.variant,
                "dreamx.seed": str(seed),
                "dreamx.config": config_json(scene, render, record, bag)}
    done = write_episode_bag(out, world, scripted_plan(world), scene, render, record, bag, metadata)
    return EpisodeSummary(path=out, seed=seed, success=done.success, stage=done.stage,
                          steps=done.steps, messages=done.messages,
                          duration_s=scene.steps * scene.control_period)
