"""`dreamx-phi dataset`: record world-model training episodes (scripted and perturbed plans).

Examples::

    dreamx-phi dataset --out /data/bags --episodes 100            # train seeds 10000..
    dreamx-phi dataset --out /data/heldout --held-out --episodes 8 # held-out seeds 90000..
    dreamx-phi dataset --out /data/switched --first-seed 12000 --episodes 30 \
        --weights wrong_arm=2 grasp_offset=1 high_meet=1 --switch-time 0.8 3.0

Each (task, variant, seed) gives one bag, ``<task>_<variant>_seed<NNNNN>_<kind>``; bags already
in ``--out`` are skipped, so rerunning the same command resumes an interrupted run. See
``dreamx_phi_ros.sim.dataset`` for the plan kinds.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace
from pathlib import Path

from dreamx_phi_ros.sim.config import CAMERAS, TASKS, VARIANTS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder of the bags")
    parser.add_argument("--episodes", type=int, default=100,
                        help="seeds per task and variant (default 100)")
    parser.add_argument("--first-seed", type=int, default=None,
                        help="first seed (default: 10000, or 90000 with --held-out)")
    parser.add_argument("--held-out", action="store_true",
                        help="record held-out seeds (90000-99999), never used for training")
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--cameras", nargs="+", choices=CAMERAS, default=["angle"])
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--record-every", type=int, default=5,
                        help="record every N-th 50 Hz control step (default 5: 10 Hz)")
    parser.add_argument("--only-scripted", action="store_true",
                        help="every episode follows the scripted plan (no perturbed plans)")
    parser.add_argument("--weights", nargs="+", metavar="KIND=W", default=None,
                        help="plan-kind mix, e.g. wrong_arm=2 high_meet=1 (default: the built-in "
                             "mix of every kind)")
    parser.add_argument("--switch-time", nargs=2, type=float, metavar=("LO", "HI"), default=None,
                        help="perturbed plans take over from the scripted plan at a time drawn "
                             "in [LO, HI] s, as candidates do (default: from t = 0)")
    parser.add_argument("--every-kind", action="store_true",
                        help="record each seed under every kind of --weights (positive weight) "
                             "instead of one drawn kind: episodes that share a start")
    parser.add_argument("--no-progress", action="store_true")


def parse_weights(items: list[str]) -> tuple[tuple[str, float], ...]:
    """``["wrong_arm=2", "scripted=1"]`` -> ``(("wrong_arm", 2.0), ...)``; kinds checked later."""
    from dreamx_phi_ros.sim.errors import SimError

    out = []
    for item in items:
        kind, sep, value = item.partition("=")
        try:
            weight = float(value)
        except ValueError:
            weight = math.nan
        if not sep or not kind or not math.isfinite(weight):
            raise SimError(f"--weights {item!r}: expected KIND=WEIGHT, e.g. wrong_arm=2")
        out.append((kind, weight))
    return tuple(out)


def run(args: argparse.Namespace) -> int:
    from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig
    from dreamx_phi_ros.sim.dataset import (
        HELD_OUT_SEEDS,
        TRAIN_SEEDS,
        DatasetConfig,
        record_dataset,
    )
    from dreamx_phi_ros.sim.errors import SimError
    from dreamx_phi_ros.sim.render import ensure_headless_gl

    ensure_headless_gl()
    first = args.first_seed
    if first is None:
        first = HELD_OUT_SEEDS.start if args.held_out else TRAIN_SEEDS.start
    config = DatasetConfig(tasks=tuple(args.tasks), variants=tuple(args.variants),
                           first_seed=first, episodes=args.episodes, held_out=args.held_out)
    if args.only_scripted and args.weights:
        raise SimError("--only-scripted and --weights exclude each other")
    if args.only_scripted:
        config = replace(config, weights=(("scripted", 1.0),))
    if args.weights:
        config = replace(config, weights=parse_weights(args.weights))
    if args.every_kind:
        config = replace(config, every_kind=True)
    if args.switch_time is not None:
        config = replace(config, switch_time=(args.switch_time[0], args.switch_time[1]))
    render = RenderConfig(cameras=tuple(args.cameras), height=args.height, width=args.width)
    record = RecordConfig(record_every=args.record_every)
    started = time.perf_counter()
    done = record_dataset(args.out, config, render, record, BagConfig(),
                          show_progress=not args.no_progress)
    new = [d for d in done if d.success is not None]
    ok = sum(bool(d.success) for d in new)
    elapsed = time.perf_counter() - started
    rate = len(new) / elapsed * 3600 if new and elapsed > 0 else 0.0
    print(f"dataset {args.out}: {len(done)} episodes ({len(done) - len(new)} already there, "
          f"{len(new)} recorded, {ok} of them successful), {elapsed:.0f} s, "
          f"{rate:.0f} episodes/hour")
    return 0
