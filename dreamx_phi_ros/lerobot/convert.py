"""`dreamx-phi convert BAG... --out DIR`: rosbag2 recordings -> a LeRobot dataset (v2.1 or v3.0).

Each bag is converted in a worker process into ``DIR.parts/`` (its episodes staged: numeric table,
videos, metadata); the dataset is then assembled into a temporary folder next to DIR and renamed
into place, so an interrupted run leaves any earlier DIR untouched and ``--resume`` re-uses every
bag already staged. Bags that cannot be converted are listed with the reason; the exit status is
0 when everything was converted, 1 when anything was skipped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict
from pathlib import Path
from typing import Any

from dreamx_phi_ros.lerobot.errors import ConfigError, ConvertError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the ``convert`` subcommand."""
    parser.add_argument("bags", nargs="+", type=Path, metavar="BAG", help="rosbag2 folders")
    parser.add_argument("--out", type=Path, required=True, help="dataset folder to create")
    parser.add_argument(
        "--format",
        choices=("v2.1", "v3.0"),
        default="v3.0",
        help="LeRobot format (v2.1: lerobot <= 0.3.3; v3.0: lerobot >= 0.4)",
    )
    parser.add_argument("--config", type=Path, default=None, help="topic map YAML")
    parser.add_argument(
        "--fps", type=int, default=None, help="frame rate of the dataset (default: the topic map's, 30)"
    )
    parser.add_argument("--workers", type=int, default=1, help="bags converted in parallel")
    parser.add_argument("--vcodec", choices=("libsvtav1", "h264"), default="libsvtav1")
    parser.add_argument("--preset", type=int, default=None, help="svt-av1 preset (default 12)")
    parser.add_argument(
        "--encoder-threads",
        type=int,
        default=None,
        help="threads per video encoder (default: cores / workers when --workers > 1, else "
        "the encoder's choice)",
    )
    parser.add_argument("--resume", action="store_true", help="continue an interrupted conversion into --out")
    parser.add_argument(
        "--keep-parts",
        action="store_true",
        help="keep DIR.parts after success (to add bags later with --resume)",
    )


def _fingerprint(bag: Path) -> str:
    h = hashlib.sha256(str(bag.resolve()).encode())
    if bag.is_dir():
        for f in sorted(bag.iterdir()):
            st = f.stat()
            h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def _unique_bags(bags: list[Path]) -> list[Path]:
    """The bags in order, each once (shell globs easily name one twice: `run1 run1/`)."""
    seen: set[Path] = set()
    unique: list[Path] = []
    for bag in bags:
        key = bag.resolve()
        if key in seen:
            print(f"note: {bag} is given twice; it is converted once", file=sys.stderr)
            continue
        seen.add(key)
        unique.append(bag)
    return unique


def _check_resume_keeps(out: Path, bags: list[Path]) -> None:
    """``--resume`` builds ``out`` again from the bags given: refuse when that would drop bags
    that ``out`` holds (given in an earlier run, not this one), rather than lose them silently."""
    report = out / "meta" / "conversion.json"
    try:
        episodes = json.loads(report.read_text(encoding="utf-8"))["episodes"]
        held = [Path(b) for b in dict.fromkeys(str(e["bag"]) for e in episodes)]  # with episodes
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ConvertError(f"{out} exists but {report} cannot be read ({error}), so --resume cannot "
                           "tell which bags it holds; choose another --out") from None
    # by path, or by folder name: a path recorded relative to another working folder
    given = {b.resolve() for b in bags} | {Path(b.resolve().name) for b in bags}
    missing = [str(b) for b in held if b.resolve() not in given and Path(b.name) not in given]
    if missing:
        shown = ", ".join(missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
        raise ConvertError(
            f"--resume builds {out} again from the bags given, and {len(missing)} bag(s) it holds "
            f"are not among them: {shown}; give them again to keep them, or choose another --out")


def _bag_bytes(bag: Path) -> int:
    return sum(f.stat().st_size for f in bag.iterdir() if f.is_file()) if bag.is_dir() else 0


def _job(
    bag: str, stage: str, topic_map: Any, video: Any, fmt: str, optional: dict[str, bool]
) -> dict[str, Any]:
    """Worker: stage one bag; a bag-level error becomes ``{"error": message}``."""
    from dreamx_phi_ros.lerobot.episode import convert_bag

    stage_dir = Path(stage)
    tmp = stage_dir.with_name(stage_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        result = convert_bag(Path(bag), tmp, topic_map, video, fmt, optional)  # type: ignore[arg-type]
    except ConvertError as error:
        shutil.rmtree(tmp, ignore_errors=True)
        message = str(error)
        return {"bag": bag, "error": message if bag in message else f"{bag}: {message}"}
    except Exception as error:  # a bug or an unforeseen library failure: report, keep going
        shutil.rmtree(tmp, ignore_errors=True)
        return {"bag": bag, "error": f"{bag}: unexpected {type(error).__name__}: {error}"}
    (tmp / "result.json").write_text(json.dumps(result), encoding="utf-8")
    shutil.rmtree(stage_dir, ignore_errors=True)
    tmp.rename(stage_dir)
    return result


def _holds_episodes(parts: Path) -> bool:
    """Whether a finished stage in ``parts`` holds an episode, what ``--resume`` would re-use
    (a bag whose every piece was skipped, say as stale, leaves a stage without one)."""
    for done in parts.glob("bag-*/result.json"):
        try:
            if json.loads(done.read_text(encoding="utf-8")).get("episodes"):
                return True
        except (OSError, ValueError):  # unreadable: keep the folder, as for anything unknown
            return True
    return False


def _recover(out: Path) -> None:
    """Undo what a run killed mid-way through the final swap left: a dataset moved aside to
    ``<out>.old-<pid>`` comes back when ``<out>`` is missing; temporary folders are removed."""
    for tmp in out.parent.glob(f"{out.name}.tmp-*"):
        shutil.rmtree(tmp, ignore_errors=True)
    olds = sorted(out.parent.glob(f"{out.name}.old-*"), key=lambda p: p.stat().st_mtime)
    if olds and not out.exists():
        olds.pop().rename(out)
    for old in olds:
        shutil.rmtree(old, ignore_errors=True)


def _episode_line(index: int, staged: Any) -> str:
    """One line of synchronisation figures for an episode (the JSON report has them per stream)."""
    ages = {  # None: no frame had a message of the stream (an infinite age)
        k: math.inf if v["max_age_s"] is None else float(v["max_age_s"])
        for k, v in staged.meta["sync"]["streams"].items()
        if "max_age_s" in v
    }
    worst = max(ages, key=lambda k: ages[k]) if ages else "-"
    total = {
        f: sum(int(v.get(f, 0)) for v in staged.meta["sync"]["streams"].values())
        for f in ("held", "interpolated", "dropped", "stale", "duplicates", "fallback")
    }
    age = ages[worst] if ages else 0.0
    return (
        f"episode {index} ({Path(staged.bag).name}): {staged.length} frames; max age {age:.3f} s "
        f"({worst}); held {total['held']}, interpolated {total['interpolated']}, messages unused "
        f"{total['dropped']}, left out for an equal stamp {total['duplicates']}, stale "
        f"{total['stale']}, action fallbacks {total['fallback']}"
    )


def run(args: argparse.Namespace) -> int:
    """Convert, assemble, print the summary; exit status 1 if anything was skipped."""
    from tqdm import tqdm

    from dreamx_phi_ros.lerobot import episode as ep_mod
    from dreamx_phi_ros.lerobot import layout, writer_v21, writer_v30
    from dreamx_phi_ros.lerobot.bag import Bag, custom_data, is_candidate_set, listed_topics
    from dreamx_phi_ros.lerobot.errors import BagError
    from dreamx_phi_ros.lerobot.topics import load_topic_map
    from dreamx_phi_ros.lerobot.video import VideoConfig
    from dreamx_phi_ros.sim.bag import write_json_atomic

    started = time.perf_counter()
    if args.workers < 1:
        raise ConfigError(f"--workers={args.workers}: expected a positive number of processes")
    topic_map = load_topic_map(args.config)
    try:
        topic_map = topic_map.with_fps(args.fps)
    except ConfigError as error:
        raise ConfigError(f"--fps: {error}") from None
    threads = args.encoder_threads
    if threads is None and args.workers > 1:  # one encoder per core: no thread oversubscription
        threads = max(1, (os.cpu_count() or 1) // args.workers)
    video = VideoConfig(vcodec=args.vcodec, preset=args.preset, threads=threads)
    out: Path = args.out
    parts = out.with_name(out.name + ".parts")
    _recover(out)
    if out.exists() and not args.resume:
        raise ConvertError(
            f"{out} exists; pass --resume to continue a conversion into it, or choose another --out"
        )
    if parts.exists() and not args.resume:
        raise ConvertError(
            f"{parts} holds an unfinished conversion; pass --resume to continue it or delete {parts}"
        )
    bags = _unique_bags(list(args.bags))
    if out.exists():
        _check_resume_keeps(out, bags)

    # 1. which optional features every bag has (a dataset has one feature set)
    skipped: list[str] = []
    readable: list[Path] = []
    bag_topics: dict[Path, set[str]] = {}
    for bag in bags:
        if is_candidate_set(bag):
            skipped.append(
                f"{bag}: a candidate set (`dreamx-phi sim candidates`: one start observation, "
                "then each candidate plan's simulated future), not a recorded episode; "
                "`dreamx-phi score` and `dreamx-phi eval --candidates` read it"
            )
            continue
        try:
            topics = listed_topics(bag)
            if topics is None:  # no usable metadata.yaml: open the bag for its error message
                with Bag(bag) as b:
                    topics = {t: b.count(t) for t in b.topics}
            bag_topics[bag] = {t for t, n in topics.items() if n > 0}
            readable.append(bag)
        except BagError as error:
            skipped.append(str(error))
    optional: dict[str, bool] = {}
    not_exported: list[str] = []
    for key, cfg in ep_mod.optional_features(topic_map).items():
        lacking = [str(b) for b in readable if not any(t in bag_topics[b] for t in cfg.topics)]
        optional[key] = bool(readable) and not lacking
        if lacking and len(lacking) < len(readable):  # some bags have it: say why it is left out
            not_exported.append(
                f"optional feature {key} is not exported: {', '.join(lacking)} "
                f"{'has' if len(lacking) == 1 else 'have'} no {' or '.join(cfg.topics)} (a dataset "
                "has one feature set; convert these bags into another dataset to keep it)"
            )
    settings = {
        "format": args.format,
        "topic_map": repr(topic_map),
        "video": {k: v for k, v in asdict(video).items() if k != "threads"},
        "optional": optional,
    }
    parts.mkdir(parents=True, exist_ok=True)
    settings_path = parts / "settings.json"
    if settings_path.exists():
        if json.loads(settings_path.read_text(encoding="utf-8")) != json.loads(json.dumps(settings)):
            raise ConvertError(
                f"{parts} was made with other settings (format, topic map, fps, "
                f"codec or feature set); use the same options or delete {parts}"
            )
    else:
        write_json_atomic(settings_path, settings)  # a killed run leaves no half-written file

    # 2. stage every bag (re-using what an earlier run finished)
    results: dict[Path, dict[str, Any]] = {}
    todo: list[tuple[Path, Path]] = []
    for bag in readable:  # a stage per bag, by path and contents: the order does not matter
        stage = parts / f"bag-{_fingerprint(bag)}"
        done = stage / "result.json"
        if done.exists():
            results[bag] = json.loads(done.read_text(encoding="utf-8"))
        else:
            todo.append((bag, stage))
    bar = tqdm(total=len(readable), initial=len(results), desc="convert", unit="bag", disable=None)
    job_args = [(str(b), str(s), topic_map, video, args.format, optional) for b, s in todo]
    if args.workers == 1 or len(todo) <= 1:
        for (bag, _), a in zip(todo, job_args, strict=True):
            results[bag] = _job(*a)
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=min(args.workers, len(todo))) as pool:
            futures: dict[Future[dict[str, Any]], Path] = {
                pool.submit(_job, *a): bag for (bag, _), a in zip(todo, job_args, strict=True)
            }
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    try:
                        results[futures[future]] = future.result()
                    except Exception as error:  # a worker died (killed, out of memory, crash)
                        bag = futures[future]
                        results[bag] = {
                            "bag": str(bag),
                            "error": f"{bag}: the worker converting it "
                            f"died ({type(error).__name__}: {error})",
                        }
                    bar.update(1)
    bar.close()

    # 3. assemble in input order
    staged: list[layout.Staged] = []
    report_bags = []
    for bag in readable:
        result = results[bag]
        if "error" in result:
            skipped.append(result["error"])
            report_bags.append({"bag": str(bag), "error": result["error"]})
            continue
        skipped.extend(result["skipped"])
        stage = parts / f"bag-{_fingerprint(bag)}"
        for e in result["episodes"]:
            staged.append(layout.load_staged(stage / e["dir"], str(bag)))
        report_bags.append(result)
    if not staged:
        if not _holds_episodes(parts):  # nothing staged: nothing to resume, so a rerun
            shutil.rmtree(parts, ignore_errors=True)  # with other options may start afresh
        raise ConvertError("no episode could be converted:\n  " + "\n  ".join(skipped))
    keys = ep_mod.video_keys(topic_map, optional)
    first = staged[0]
    kept: list[layout.Staged] = []
    extras = {
        k: list(names) if (names := topic_map.extras[k].names) else None
        for k in ep_mod.extra_keys(topic_map, optional)
    }
    for s in staged:
        lacking = [k for k in extras if k not in s.meta["stats"]]
        if lacking:  # every bag has these topics, so only parts staged with other settings lack them
            raise ConvertError(
                f"{s.dir}: staged episode lacks extra feature(s) {lacking} (stale parts? delete "
                f"{parts} and convert again)"
            )
    for s in staged:
        if s.meta["shapes"] != first.meta["shapes"]:
            diff = ", ".join(
                f"{k} {v[0]}x{v[1]} (dataset: {first.meta['shapes'][k][0]}x{first.meta['shapes'][k][1]})"
                for k, v in s.meta["shapes"].items()
                if first.meta["shapes"].get(k) != v
            )
            skipped.append(
                f"{s.bag} ({s.dir.name}): image size differs from the dataset's (set by {first.bag}): "
                f"{diff}; convert bags of another size into another dataset"
            )
            continue
        other = [k for k in extras if len(s.meta["stats"][k]["mean"]) != len(first.meta["stats"][k]["mean"])]
        if other:
            skipped.append(
                f"{s.bag} ({s.dir.name}): extra feature(s) {other} of another length than in "
                f"{first.bag}; convert these bags into another dataset"
            )
            continue
        kept.append(s)
    extra_dims = {k: len(first.meta["stats"][k]["mean"]) for k in extras}
    features = layout.build_features(
        [k for k, _, _ in keys],
        first.meta["shapes"],
        layout.state_names(list(topic_map.arms)),
        extras,
        extra_dims,
    )
    tasks = list(dict.fromkeys(t for s in kept for t in s.meta["tasks"]))
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        writer = writer_v21 if args.format == "v2.1" else writer_v30
        writer.write(
            tmp,
            kept,
            features=features,
            fps=topic_map.fps,
            robot_type=topic_map.robot_type,
            tasks=tasks,
        )
        episodes_report = [
            {
                "episode_index": e,
                "bag": s.bag,
                "start_s": s.meta["start_s"],
                "length": s.length,
                "sync": s.meta["sync"],
            }
            for e, s in enumerate(kept)
        ]
        layout.write_json(
            tmp / layout.REPORT_PATH,
            {
                "bags": [{"bag": str(b), "fingerprint": _fingerprint(b),
                          **({"custom_data": c} if (c := custom_data(b)) else {})}
                         for b in readable],
                "depth_max_m": topic_map.depth_max_m,
                "episodes": episodes_report,
                "skipped": skipped,
                "not_exported": not_exported,
            },
        )
        if out.exists():
            old = out.with_name(f"{out.name}.old-{os.getpid()}")
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not args.keep_parts:
        shutil.rmtree(parts, ignore_errors=True)

    # 4. summary
    elapsed = time.perf_counter() - started
    frames = sum(s.length for s in kept)
    stale = sum(int(s.meta["sync"]["stale_frames"]) for s in kept)
    dropped = sum(int(s.meta["sync"]["dropped_frames"]) for s in kept)
    mb = sum(_bag_bytes(b) for b in readable) / 1e6
    for e, s in enumerate(kept[:20]):
        print(_episode_line(e, s))
    if len(kept) > 20:
        print(f"... {len(kept) - 20} more episode(s) in {out / layout.REPORT_PATH}")
    for note in not_exported:
        print(note, file=sys.stderr)
    for reason in skipped:
        print(f"skipped: {reason}", file=sys.stderr)
    print(
        f"converted {len({s.bag for s in kept})}/{len(bags)} "
        f"bag(s) -> {len(kept)} episode(s), {frames} frames ({args.format}, {topic_map.fps} fps) "
        f"in {elapsed:.1f} s ({frames / elapsed:.1f} frames/s, {mb / elapsed:.1f} MB/s); "
        f"stale frames filled {stale}, dropped {dropped}; skipped {len(skipped)}; "
        f"sync report: {out / layout.REPORT_PATH}"
    )
    return 1 if skipped else 0
