"""Simulator throughput: recorded episodes per hour and bag megabytes per simulated second.

Run from the repository root: ``MUJOCO_GL=egl .venv/bin/python -m bench.sim`` (defaults: the
recording defaults, 2 episodes per task; ``--record-every 5`` for 10 Hz, ``--height/--width`` for
other sizes, ``--candidates`` to time one candidate set too). Bags go to a temporary folder that
is deleted afterwards. Also prints physics-only episodes per hour (the scripted plan without
rendering or writing), the ceiling the renderer and encoder eat into.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.errors import SimError


def _bag_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.iterdir()) / 1e6


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task")
    parser.add_argument("--record-every", type=int, default=RecordConfig().record_every)
    parser.add_argument("--height", type=int, default=RenderConfig().height)
    parser.add_argument("--width", type=int, default=RenderConfig().width)
    parser.add_argument("--candidates", action="store_true", help="also time a candidate set")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.record_every < 1:
        parser.error("--episodes and --record-every: expected ints >= 1")
    try:
        render = RenderConfig(height=args.height, width=args.width)
    except SimError as exc:
        parser.error(f"--height, --width: {exc}")
    record = RecordConfig(record_every=args.record_every)

    from dreamx_phi_ros.sim.candidates import CandidateConfig, write_candidates
    from dreamx_phi_ros.sim.episode import command
    from dreamx_phi_ros.sim.policies import scripted_plan
    from dreamx_phi_ros.sim.record import record_episode
    from dreamx_phi_ros.sim.render import ensure_headless_gl
    from dreamx_phi_ros.sim.scene import load_scene
    from dreamx_phi_ros.sim.world import World

    ensure_headless_gl()
    bag = BagConfig()
    print(f"cameras {list(render.cameras)} at {render.height}x{render.width}, rgb+depth+mask, "
          f"every {record.record_every} control step(s) "
          f"({1 / (record.record_every * SceneConfig().control_period):.0f} Hz), "
          f"{bag.storage} + {bag.mcap_compression}, {args.episodes} episode(s) per task")
    with tempfile.TemporaryDirectory(prefix="bench-sim-") as tmp:
        for task in ("transfer_cube", "insertion"):
            scene = SceneConfig(task=task)
            start = time.perf_counter()
            for seed in range(args.episodes):
                world = World(load_scene(scene), scene)
                world.reset(seed)
                plan = scripted_plan(world)
                for i in range(scene.steps):
                    command(world, plan, (i + 1) * scene.control_period)
                    world.step()
            physics_s = (time.perf_counter() - start) / args.episodes
            start = time.perf_counter()
            megabytes = 0.0
            for seed in range(args.episodes):
                path = Path(tmp) / f"{task}_{seed}"
                record_episode(path, seed, scene, render, record, bag)
                megabytes += _bag_mb(path)
            episode_s = (time.perf_counter() - start) / args.episodes
            simulated = args.episodes * scene.episode_duration
            print(f"{task:14s} recording: {episode_s:6.1f} s/episode = {3600 / episode_s:6.0f} "
                  f"episodes/hour; bag {megabytes / simulated:5.2f} MB per simulated s "
                  f"({megabytes / args.episodes:5.1f} MB per {scene.episode_duration:.0f}-s "
                  f"episode); physics only {3600 / physics_s:6.0f} episodes/hour")
            if args.candidates:
                start = time.perf_counter()
                results = write_candidates(Path(tmp) / f"{task}_candidates", 0, scene, render,
                                           record, bag, CandidateConfig())
                took = time.perf_counter() - start
                print(f"{task:14s} candidates: {len(results)} in {took:.1f} s "
                      f"({took / len(results):.1f} s each), "
                      f"{_bag_mb(Path(tmp) / f'{task}_candidates'):.1f} MB")


if __name__ == "__main__":
    main()
