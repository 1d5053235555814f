"""`dreamx-phi sim record|candidates`: scripted demonstrations and candidate plans as bags.

Examples::

    dreamx-phi sim record --task transfer_cube --episodes 20 --seed 0 --out runs/sim
    dreamx-phi sim record --task insertion --variant randomised --storage sqlite3 --out runs/sim
    dreamx-phi sim candidates --task transfer_cube --seed 3 --out runs/candidates

Bags are named ``<task>_<variant>_seed<NNNN>`` (``..._candidates`` for candidate sets) inside
``--out``; each is written atomically. Same seed and options, same bag content.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from dreamx_phi_ros.sim.config import (
    CAMERAS,
    STORAGES,
    TASKS,
    TRANSPORTS,
    VARIANTS,
    BagConfig,
    RecordConfig,
    RenderConfig,
    SceneConfig,
)
from dreamx_phi_ros.sim.errors import SimError


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", choices=TASKS, default="transfer_cube")
    parser.add_argument("--variant", choices=VARIANTS, default="clean",
                        help="clean scene or randomised lighting/colours/textures/distractors")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (created)")
    parser.add_argument("--cameras", nargs="+", choices=CAMERAS, default=["top", "angle"])
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--plan-period", type=float, default=0.1,
                        help="seconds between planned poses (the model's frame period)")
    parser.add_argument("--plan-horizon", type=int, default=16,
                        help="planned steps after the current pose (16: 17 poses)")
    parser.add_argument("--storage", choices=STORAGES, default="mcap")
    parser.add_argument("--image-transport", choices=TRANSPORTS, default="compressed")
    parser.add_argument("--depth-transport", choices=TRANSPORTS, default="compressed")
    parser.add_argument("--jpeg-quality", type=int, default=90)
    parser.add_argument("--no-depth", action="store_true", help="do not record depth")
    parser.add_argument("--no-mask", action="store_true", help="do not record object masks")
    parser.add_argument("--no-compression", action="store_true",
                        help="plain MCAP chunks instead of zstd")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="ACTION", required=True)
    record = sub.add_parser("record", help="record scripted episodes, one bag each")
    _common(record)
    record.add_argument("--episodes", type=int, default=1, help="episodes (seeds seed..)")
    record.add_argument("--record-every", type=int, default=1,
                        help="record every N-th 50 Hz control step (5: 10 Hz)")
    cands = sub.add_parser("candidates", help="simulate candidate plans from a start state")
    _common(cands)
    cands.add_argument("--sets", type=int, default=1, help="candidate sets (seeds seed..)")
    cands.add_argument("--kinds", nargs="+", default=None,
                       help="candidate kinds (default: all that apply to the task)")
    cands.add_argument("--start-time", type=float, default=0.0,
                       help="seconds into the scripted episode where candidates start (a "
                            "multiple of --plan-period before the episode end)")


def _configs(args: argparse.Namespace) -> tuple[SceneConfig, RenderConfig, RecordConfig,
                                                BagConfig]:
    scene = SceneConfig(task=args.task, variant=args.variant)
    render = RenderConfig(cameras=tuple(args.cameras), height=args.height, width=args.width,
                          depth=not args.no_depth, mask=not args.no_mask)
    record = RecordConfig(record_every=getattr(args, "record_every", 1),
                          plan_period=args.plan_period, plan_horizon=args.plan_horizon)
    bag = BagConfig(storage=args.storage, image_transport=args.image_transport,
                    depth_transport=args.depth_transport, jpeg_quality=args.jpeg_quality,
                    mcap_compression="none" if args.no_compression else "zstd")
    return scene, render, record, bag


def bag_name(task: str, variant: str, seed: int, suffix: str = "") -> str:
    return f"{task}_{variant}_seed{seed:04d}{suffix}"


def _bag_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.iterdir()) / 1e6


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dreamx_phi_ros.sim.render import ensure_headless_gl

    ensure_headless_gl()
    scene, render, record, bag = _configs(args)
    if args.seed < 0:
        raise SimError(f"--seed {args.seed} is not valid; expected >= 0")
    count = args.episodes if args.sim_command == "record" else args.sets
    if count < 1:
        raise SimError(f"the number of bags must be >= 1, got {count}")
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    successes = 0
    megabytes = 0.0
    seeds = range(args.seed, args.seed + count)
    if args.sim_command == "record":
        from dreamx_phi_ros.sim.record import record_episode

        for seed in tqdm(seeds, desc=f"sim record {scene.task}", unit="episode"):
            path = args.out / bag_name(scene.task, scene.variant, seed)
            summary = record_episode(path, seed, scene, render, record, bag)
            successes += summary.success
            megabytes += _bag_mb(path)
        print(f"recorded {count} {scene.task} ({scene.variant}) episodes to {args.out}: "
              f"{successes}/{count} successful, {megabytes:.1f} MB, "
              f"{time.perf_counter() - started:.1f} s")
        return 0
    from dreamx_phi_ros.sim.candidates import CandidateConfig, write_candidates

    candidates = CandidateConfig(kinds=tuple(args.kinds) if args.kinds else None,
                                 start_time=args.start_time)
    total = 0
    for seed in tqdm(seeds, desc=f"sim candidates {scene.task}", unit="set"):
        path = args.out / bag_name(scene.task, scene.variant, seed, "_candidates")
        results = write_candidates(path, seed, scene, render, record, bag, candidates)
        successes += sum(r.outcome.success for r in results)
        total += len(results)
        megabytes += _bag_mb(path)
    print(f"simulated {count} candidate set(s) of {scene.task} ({scene.variant}) to {args.out}: "
          f"{total} candidates, {successes} successful, {megabytes:.1f} MB, "
          f"{time.perf_counter() - started:.1f} s")
    return 0
