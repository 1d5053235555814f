"""Small, fast simulator recordings shared by the simulator tests (built once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.record import EpisodeSummary, record_episode

# 1.2 s of transfer cube at 10 Hz, tiny images: every topic, in seconds.
SHORT_SCENE = SceneConfig(task="transfer_cube", episode_duration=1.2)
TINY_RENDER = RenderConfig(cameras=("top", "angle"), height=48, width=64)
TEN_HZ = RecordConfig(record_every=5)


def record_short(path: Path, seed: int = 3, *, bag: BagConfig | None = None,
                 scene: SceneConfig = SHORT_SCENE) -> EpisodeSummary:
    return record_episode(path, seed, scene, TINY_RENDER, TEN_HZ, bag or BagConfig())


@pytest.fixture(scope="session")
def short_bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, EpisodeSummary]:
    """One short episode per storage plugin."""
    root = tmp_path_factory.mktemp("sim-bags")
    return {storage: record_short(root / f"short_{storage}", bag=BagConfig(storage=storage))
            for storage in ("mcap", "sqlite3")}
