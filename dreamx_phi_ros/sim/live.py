"""The live simulator's core, free of rclpy: episodes back to back, one message batch per tick.

:class:`LiveSim` owns a world, a renderer and the scripted plan. Each :meth:`LiveSim.tick`
advances ``record_every`` control steps and returns the (relative topic, message) pairs of the new
state in the requested flavour; when an episode ends the next seed starts. Stamps are simulation
time, continuous across episodes (each episode starts one tick after the previous one ended).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.episode import Step, command, observe, seconds_to_ns
from dreamx_phi_ros.sim.messages import Flavour
from dreamx_phi_ros.sim.policies import Plan, scripted_plan
from dreamx_phi_ros.sim.render import SceneRenderer
from dreamx_phi_ros.sim.scene import load_scene
from dreamx_phi_ros.sim.tasks import Outcome, outcome
from dreamx_phi_ros.sim.topics import step_messages
from dreamx_phi_ros.sim.world import World


@dataclass(frozen=True, slots=True)
class EpisodeEnd:
    seed: int
    outcome: Outcome


class LiveSim:
    """Back-to-back scripted episodes producing ROS messages (a context manager: frees GL)."""

    def __init__(self, scene: SceneConfig, render: RenderConfig, record: RecordConfig,
                 bag: BagConfig, *, seed: int = 0, flavour: Flavour = "rclpy") -> None:
        self.scene, self.render, self.record, self.bag = scene, render, record, bag
        self.flavour: Flavour = flavour
        self.seed = seed
        self.offset_ns = 0
        self.finished: list[EpisodeEnd] = []
        self._renderer: SceneRenderer | None = None
        self._start(seed)

    def _start(self, seed: int) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self.world = World(load_scene(self.scene, seed), self.scene)
        self.world.reset(seed)
        self.plan: Plan = scripted_plan(self.world)
        self._renderer = SceneRenderer(self.world, self.render)
        self.step_index = 0

    @property
    def period(self) -> float:
        """Simulated seconds per tick."""
        return self.record.record_every * self.scene.control_period

    def observe(self) -> Step:
        stamp = self.offset_ns + seconds_to_ns(self.step_index * self.scene.control_period)
        return observe(self.world, self._renderer, self.plan, self.record, self.scene.instruction,
                       stamp)

    def messages(self) -> list[tuple[str, Any]]:
        """Messages of the current state."""
        return list(step_messages(self.observe(), self.bag, self.flavour))

    def stamp_ns(self) -> int:
        return self.offset_ns + seconds_to_ns(self.step_index * self.scene.control_period)

    def tick(self) -> list[tuple[str, Any]]:
        """Advance one tick (starting the next episode at the end) and return its messages."""
        if self.step_index >= self.scene.steps:
            self.finished.append(EpisodeEnd(self.seed, outcome(self.world)))
            # The next episode starts one tick after the last state, so stamps keep increasing.
            self.offset_ns += seconds_to_ns(self.scene.steps * self.scene.control_period
                                            + self.period)
            self.seed += 1
            self._start(self.seed)
            return self.messages()
        for _ in range(self.record.record_every):
            if self.step_index >= self.scene.steps:
                break
            command(self.world, self.plan, (self.step_index + 1) * self.scene.control_period)
            self.world.step()
            self.step_index += 1
        return self.messages()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> LiveSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
