"""`dreamx-phi score BAG`: predict and rank candidate plans on a recorded bag; write a report.

For each chosen observation time (by default evenly spaced plan stamps, ``--limit`` of them; or
``--at`` times in seconds from the bag's first camera frame) the candidates are the bag's plans
at that stamp (the recorded one and any candidate sets, see :mod:`.replay`) plus the plans of a
``--candidates`` file. Each is predicted from the camera frame at that time (one ``predict_many``
call per horizon) and scored against the recorded future (the camera at ``stamp + k * period``:
PSNR and SSIM over k >= 1) and, with ``--goal``, by the distance of its final frame to the goal
image. Candidates are ranked by goal distance when there is a goal, else by PSNR.

Plans are predicted up to ``--horizon`` frames (pose 0 included; by default the model's
``max_frames``, one window). A longer horizon chains windows, each starting from the previous
window's last predicted frame (:mod:`dreamx_phi_ros.predictor.chain`), so that a goal reached
after 1.6 s can be compared; errors compound over the windows. The bag's longer plans are cut at
the horizon; a ``--candidates`` file's longer plans are refused (they were written for this run).
With a goal, each candidate's distance is that of its own last predicted frame (a plan that ends
earlier is judged where it ends). Candidates with equal scores share a rank.

The observation for a plan stamp is the last camera frame at or before it (within half a plan
period): a frame recorded after the stamp would show the model part of the future.

The report folder holds ``index.html``, ``sheets/*.png``, ``videos/*.mp4``, ``results.json`` and
``predictions/`` (an MCAP rosbag2 bag). It is built in a temporary folder and renamed into place.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.predictor.api import ARM_NAMES, PredictorLike
from dreamx_phi_ros.predictor.chain import predict_chained
from dreamx_phi_ros.predictor.core import GRIPPER_TOLERANCE, Plan
from dreamx_phi_ros.scoring import metrics, report
from dreamx_phi_ros.scoring.replay import Candidate, Recording, read_recording
from msg_adapters.errors import PoseError
from msg_adapters.pose import check_rigid

POSE_TOLERANCE = 1e-4
"""How far a file plan's rotation may be from orthonormal, and its last row from [0, 0, 0, 1]."""


class ScoreError(DreamXError):
    """Scoring cannot proceed (bad arguments, missing inputs, an existing report)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class ScoreConfig:
    """One scoring run."""

    bag: Path
    out: Path
    """Report folder to create (must not exist)."""
    camera: str = "angle"
    """Camera whose images are the observations (``/observation/CAM/image[/compressed]``)."""
    limit: int = 4
    """How many observation times (evenly spaced plan stamps); 0 = every plan in the bag."""
    at_s: tuple[float, ...] = ()
    """Observation times in seconds from the first camera frame (overrides ``limit``)."""
    candidates_file: Path | None = None
    """``.npz`` with ``poses`` (K, 2, T, 4, 4), ``grippers`` (K, 2, T), optional ``names``."""
    goal: Path | None = None
    """Goal image (PNG/JPEG), resized to the model's size."""
    seed: int = 0
    horizon: int | None = None
    """Frames predicted per plan (pose 0 included); None = the model's ``max_frames``."""

    def __post_init__(self) -> None:
        if self.horizon is not None and self.horizon < 2:
            raise ScoreError(f"--horizon {self.horizon}: expected at least 2 frames (pose 0, the "
                             "observation, and one predicted frame)")
        if self.limit < 0:
            raise ScoreError(f"--limit {self.limit}: expected 0 (every plan) or more")
        for t in self.at_s:
            if not math.isfinite(t) or t < 0:
                raise ScoreError(f"--at {t}: expected a finite time in seconds, 0 or more (from "
                                 "the bag's first camera frame)")
        if self.out.exists():
            raise ScoreError(f"report folder {self.out} exists already; choose another --out or "
                             "delete it")
        for name, path in (("--candidates", self.candidates_file), ("--goal", self.goal)):
            if path is not None and not path.is_file():
                raise ScoreError(f"{name} {path}: no such file")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="rosbag2 folder (MCAP or sqlite3)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="model checkpoint folder (default: the package's default model)")
    parser.add_argument("--out", type=Path, default=None,
                        help="report folder to create (default out/score-<bag name>)")
    parser.add_argument("--camera", default=None,
                        help="observation camera (default: the one the model was trained on, "
                             "`angle` where it records none)")
    parser.add_argument("--limit", type=int, default=4,
                        help="observation times, evenly spaced over the plans (0 = all)")
    parser.add_argument("--at", type=float, nargs="+", default=(), metavar="SECONDS",
                        help="observation times in s from the first camera frame")
    parser.add_argument("--candidates", type=Path, default=None,
                        help=".npz of extra candidate plans: poses (K,2,T,4,4), grippers (K,2,T)")
    parser.add_argument("--goal", type=Path, default=None, help="goal image to rank against")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--threads", type=int, default=1,
                        help="PyTorch CPU threads (default 1; 0 = one per core, faster only on a "
                             "CPU nothing else uses)")
    parser.add_argument("--decoder", choices=("full", "tiny"), default="full",
                        help="decoder of the predictions: the VAE's (default) or the "
                             "checkpoint's tiny_decoder/ (faster)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=None, metavar="FRAMES",
                        help="frames predicted per plan, pose 0 included (default: the model's "
                             "max_frames); longer horizons chain the model's windows")


def run(args: argparse.Namespace) -> int:
    from dreamx_phi_ros import shipped
    from dreamx_phi_ros.predictor.api import load_predictor
    from dreamx_phi_ros.trained_on import camera_of

    out = args.out or Path("out") / f"score-{Path(args.bag).name}"
    if args.threads < 0:
        raise ScoreError(f"--threads {args.threads}: expected 0 (PyTorch's default) or more")
    checkpoint = (Path(args.checkpoint) if args.checkpoint is not None
                  else shipped.default_model("pass --checkpoint FOLDER"))
    if not checkpoint.is_dir():
        raise ScoreError(f"--checkpoint {checkpoint}: no such folder")
    config = ScoreConfig(bag=Path(args.bag), out=Path(out),
                         camera=camera_of(checkpoint, args.camera),
                         limit=args.limit, at_s=tuple(args.at), candidates_file=args.candidates,
                         goal=args.goal, seed=args.seed, horizon=args.horizon)
    predictor = load_predictor(str(checkpoint), device=args.device, dtype=args.dtype,
                               threads=args.threads or None, decoder=args.decoder)
    results = score_bag(config, predictor)
    best = [" = ".join(c["name"] for c in o["candidates"] if c["rank"] == 1)
            if o["ranked"] else f"unranked at {o['time_s']:.3f} s (nothing recorded then)"
            for o in results["observations"] if o["candidates"]]
    times = len(results["observations"])
    print(f"scored {results['scored']} candidates at {times} observation "
          f"time{'' if times == 1 else 's'} (best: {', '.join(best) or 'none'}) in "
          f"{results['seconds']:.1f} s; report: {config.out / 'index.html'}")
    return 0


def score_bag(config: ScoreConfig, predictor: PredictorLike) -> dict[str, Any]:
    """Predict, score and rank; write the report folder; return what results.json holds."""
    from tqdm import tqdm

    started = time.monotonic()
    size = tuple(predictor.image_size)
    horizon = config.horizon or int(predictor.max_frames)
    recording = read_recording(config.bag, camera=config.camera, image_size=size,  # type: ignore[arg-type]
                               max_frames=horizon)
    if not recording.frames:
        raise ScoreError(f"bag {config.bag}: {recording.camera_topic} has no images")
    goal = _goal(config.goal, size) if config.goal else None
    extra = _file_candidates(config.candidates_file, horizon)
    clash = sorted({c.name for c in extra} & {c.name for group in recording.plans.values()
                                               for c in group})
    if clash:
        raise ScoreError(f"--candidates {config.candidates_file}: names {clash} are plan groups "
                         f"of the bag too; rename them in the file")
    if not recording.plans and recording.refused:
        reasons = sorted({str(r["reason"]) for r in recording.refused})
        raise ScoreError(f"bag {config.bag}: all {len(recording.refused)} plans were refused "
                         f"({', '.join(reasons)}); the first: {recording.refused[0]['detail']}")
    chosen, imageless = _choose(recording, config)
    if imageless:
        print(f"warning: {len(imageless)} plan stamp(s) of {config.bag} have no "
              f"{recording.camera_topic} image within half a plan period before them and are not "
              f"scored (results.json: plans_without_image)", file=sys.stderr)
    if not chosen:
        raise ScoreError(f"bag {config.bag}: no plan has a camera image within half a plan "
                         f"period of its stamp; plans span {_span(recording)}, camera images "
                         f"{_frames_span(recording)} (are they stamped on one clock?)")
    _warn_periods(predictor, {c.plan.period_ns for s in chosen for c in recording.plans[s]}
                  | {c.plan.period_ns for c in extra}, config.bag)
    t0 = recording.stamps_ns[0]
    tmp = config.out.parent / f".{config.out.name}.partial-{os.getpid()}"
    config.out.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "sheets").mkdir(parents=True)
    (tmp / "videos").mkdir()
    observations: list[dict[str, Any]] = []
    total = sum(len(recording.plans[s]) + len(extra) for s in chosen)
    try:
        bag = report.PredictionBag(tmp / "predictions")
        try:
            with tqdm(total=total, desc="predicting", unit="plan") as progress:
                for index, stamp in enumerate(chosen):
                    candidates = list(recording.plans[stamp]) + [
                        Candidate(name=c.name, plan=_restamp(c.plan, stamp))
                        for c in extra
                    ]
                    observations.append(_score_time(index, stamp, t0, candidates, recording,
                                                    predictor, goal, config.seed, tmp, bag))
                    progress.update(len(candidates))
        finally:
            bag.close()
        ranked_by = "goal distance (lower is better)" if goal is not None else (
            "PSNR vs the recorded future (higher is better)")
        results: dict[str, Any] = {
            "bag": str(config.bag), "camera": config.camera, "model": predictor.name,
            "image_size": list(size), "ranked_by": ranked_by, "seed": config.seed,
            "horizon": horizon, "model_window": int(predictor.max_frames),
            "goal": str(config.goal) if config.goal else None,
            "observations": observations, "refused_plans": recording.refused,
            "plans_without_image": [{"stamp_ns": s, "time_s": (s - t0) / 1e9} for s in imageless],
            "scored": sum(len(o["candidates"]) for o in observations),
            "seconds": round(time.monotonic() - started, 3),
        }
        report.write_json(tmp / "results.json", results)
        (tmp / "index.html").write_text(report.index_html(results), encoding="utf-8")
        os.replace(tmp, config.out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return results


def _warn_periods(predictor: PredictorLike, periods_ns: set[int], bag: Path) -> None:
    """Warn for each plan period that is not the model's frame period (a model that records
    none, or a test double without a config, is taken as 10 fps)."""
    from dreamx_phi_ros.trained_on import trained_on_of, warn_frame_period

    trained_on = trained_on_of(predictor)
    for period_ns in sorted(periods_ns):
        warn_frame_period(trained_on, period_ns / 1e9, what=f"a plan in {bag}",
                          model=predictor.name)


def _score_time(index: int, stamp: int, t0: int, candidates: list[Candidate],
                recording: Recording, predictor: PredictorLike,
                goal: npt.NDArray[np.uint8] | None, seed: int, folder: Path,
                bag: report.PredictionBag) -> dict[str, Any]:
    period = candidates[0].plan.period_ns
    frame = recording.observation_at(stamp, period // 2)
    if frame is None:
        raise ScoreError(f"no {recording.camera_topic} frame at or up to {period / 2e9:.3f} s "
                         f"before the plan stamp {stamp}")
    instruction = recording.instruction_for_plan(stamp)
    rollouts: dict[str, npt.NDArray[np.uint8]] = {}
    for horizon in sorted({c.plan.horizon for c in candidates}):
        group = [c for c in candidates if c.plan.horizon == horizon]
        # Identical plans are one input: each is predicted once, so that they tie exactly
        # (the model's batches of another size, max_batch's chunks, round differently).
        slot: dict[bytes, int] = {}
        row = [slot.setdefault(c.plan.poses.tobytes() + c.plan.grippers.tobytes(), len(slot))
               for c in group]
        unique = [group[row.index(k)] for k in range(len(slot))]
        poses = np.stack([c.plan.poses for c in unique])
        grippers = np.stack([c.plan.grippers for c in unique])
        frames = predict_chained(predictor, frame, instruction, poses, grippers, seed=seed)
        for c, k in zip(group, row, strict=True):
            rollouts[c.name] = frames[k]
    scored: list[dict[str, Any]] = []
    psnr_at: dict[str, dict[int, float]] = {}
    for c in candidates:
        predicted = rollouts[c.name]
        stamps = c.plan.frame_stamps_ns()
        recorded = [recording.future_near(c.name, s, c.plan.period_ns // 2) for s in stamps]
        pairs = [(p, r) for k, (p, r) in enumerate(zip(predicted, recorded, strict=True))
                 if k > 0 and r is not None]
        psnr_at[c.name] = {k: metrics.psnr(p, r) for k, (p, r)
                           in enumerate(zip(predicted, recorded, strict=True))
                           if k > 0 and r is not None}
        info = recording.info.get(c.name, {})
        entry: dict[str, Any] = {
            "name": c.name, "frames": c.plan.horizon, "period_s": c.plan.period_ns / 1e9,
            "future_source": "own rollout" if c.name in recording.futures else "bag camera",
            "kind": info.get("kind"), "success": info.get("success"),
            "recorded_frames": len(pairs),
            "psnr_db": float(np.mean(list(psnr_at[c.name].values()))) if pairs else None,
            "ssim": float(np.mean([metrics.ssim(p, r) for p, r in pairs])) if pairs else None,
            "goal_distance": metrics.goal_distance(predicted[-1], goal) if goal is not None
            else None,
        }
        base = f"t{index:03d}_{c.name}"
        report.write_png(folder / "sheets" / f"{base}.png",
                         report.contact_sheet(predicted, recorded))
        report.write_mp4(folder / "videos" / f"{base}.mp4", predicted, 1e9 / c.plan.period_ns)
        # one topic per observation time: rollouts from nearby times overlap in time
        bag.write(f"/prediction/t{index:03d}/{c.name}/image", predicted, stamps,
                  recording.frame_id)
        entry.update(sheet=f"sheets/{base}.png", video=f"videos/{base}.mp4")
        scored.append(entry)
    # PSNR ranks on the frames every compared candidate has (up to the shortest one's last), so
    # a short plan is not ranked on its easier early frames against a longer plan's whole span.
    spans = [max(frames) for frames in psnr_at.values() if frames]
    ranked_frames = min(spans) if spans else 0
    if goal is not None:
        key = [e["goal_distance"] for e in scored]
    elif spans:
        shared = [[v for k, v in psnr_at[e["name"]].items() if k <= ranked_frames] for e in scored]
        key = [-float(np.mean(values)) if values else np.inf for values in shared]
    else:  # no goal and nothing recorded at the predicted times: nothing to rank by
        key = [0.0] * len(scored)
    for entry, rank in zip(scored, competition_ranks(key), strict=True):
        entry["rank"] = rank
    scored.sort(key=lambda e: e["rank"])
    return {"stamp_ns": stamp, "time_s": (stamp - t0) / 1e9, "instruction": instruction,
            "ranked": goal is not None or bool(spans),
            "psnr_ranked_frames": ranked_frames if goal is None else None, "candidates": scored}


def competition_ranks(keys: list[float]) -> list[int]:
    """Rank 1 for the lowest key; equal keys share a rank and the next rank skips (1, 1, 3)."""
    order = sorted(keys)
    return [order.index(k) + 1 for k in keys]


def _choose(recording: Recording, config: ScoreConfig) -> tuple[list[int], list[int]]:
    """(the plan stamps to score, the plan stamps that have no camera image to start from)."""
    usable = {s: recording.observation_at(s, recording.plans[s][0].plan.period_ns // 2)
              is not None for s in recording.plans}
    stamps = sorted(s for s, ok in usable.items() if ok)
    imageless = sorted(s for s, ok in usable.items() if not ok)
    if config.at_s:
        t0 = recording.stamps_ns[0]
        chosen = []
        for t in config.at_s:
            target = t0 + round(t * 1e9)
            later = [s for s in stamps if s >= target]
            if not later:
                raise ScoreError(f"--at {t}: no plan at or after {t} s; plans span "
                                 f"{_span(recording)}")
            chosen.append(later[0])
        return sorted(set(chosen)), imageless
    if config.limit == 0 or len(stamps) <= config.limit:
        return stamps, imageless
    picks = np.linspace(0, len(stamps) - 1, config.limit).round().astype(int)
    return [stamps[i] for i in sorted(set(picks.tolist()))], imageless


def _span(recording: Recording) -> str:
    if not recording.plans or not recording.stamps_ns:
        return "nothing"
    t0 = recording.stamps_ns[0]
    return (f"{(min(recording.plans) - t0) / 1e9:.3f} s to {(max(recording.plans) - t0) / 1e9:.3f}"
            " s")


def _frames_span(recording: Recording) -> str:
    t0 = recording.stamps_ns[0]
    return f"0.000 s to {(recording.stamps_ns[-1] - t0) / 1e9:.3f} s"


def _goal(path: Path, size: tuple[int, ...]) -> npt.NDArray[np.uint8]:
    import cv2

    from dreamx_phi_ros.predictor.convert import fit_frame

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ScoreError(f"--goal {path}: not a readable image")
    return fit_frame(np.ascontiguousarray(image[:, :, ::-1]), (int(size[0]), int(size[1])))


NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
"""A candidate's name: it names report files and a ROS topic (``/prediction/tNNN/NAME/image``)."""


def _file_candidates(path: Path | None, max_frames: int) -> list[Candidate]:
    """The plans of a ``--candidates`` file, checked as the node checks a plan (finite SE(3)
    poses, openings in [0, 1], a positive period) and with unique, file-safe names."""
    if path is None:
        return []
    try:
        with path.open("rb") as file:
            magic = file.read(6)
        if magic[:4] != b"PK\x03\x04" and magic != b"\x93NUMPY":  # neither a zip nor a .npy
            raise ValueError(f"the file starts with {magic!r}, not as an .npz archive (a zip)")
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):  # an .npy: one array, no names
            raise ValueError(f"one {type(loaded).__name__}, not an .npz archive of named arrays")
        with loaded as data:
            poses = np.asarray(data["poses"], np.float64)
            grippers = np.asarray(data["grippers"], np.float64)
            names = [str(n) for n in np.atleast_1d(data["names"])] if "names" in data else None
            period_s = float(data["period_s"]) if "period_s" in data else 0.1
    except (OSError, KeyError, ValueError, TypeError) as error:
        raise ScoreError(f"--candidates {path}: expected an .npz with poses and grippers "
                         f"({error})") from error
    arms = len(ARM_NAMES)
    if poses.ndim != 5 or poses.shape[1:2] != (arms,) or poses.shape[3:] != (4, 4) or (
        grippers.shape != poses.shape[:3]
    ) or poses.shape[0] < 1 or poses.shape[2] < 1:
        raise ScoreError(f"--candidates {path}: poses {poses.shape}, grippers {grippers.shape}; "
                         f"expected (K, {arms}, T, 4, 4) and (K, {arms}, T) with K, T >= 1")
    if poses.shape[2] > max_frames:
        raise ScoreError(f"--candidates {path}: horizon {poses.shape[2]} exceeds the scoring "
                         f"horizon {max_frames} (the model's max_frames unless --horizon)")
    if not np.isfinite(period_s) or period_s <= 0.0:
        raise ScoreError(f"--candidates {path}: period_s = {period_s}; expected a positive "
                         "number of seconds")
    count = poses.shape[0]
    names = names if names is not None else [f"file_{k}" for k in range(count)]
    if len(names) != count:
        raise ScoreError(f"--candidates {path}: {len(names)} names for {count} plans")
    bad = [n for n in names if not NAME.match(n)]
    if bad:
        raise ScoreError(f"--candidates {path}: names {bad} are not ROS name tokens (a letter "
                         "or '_', then letters, digits and '_'; a name names a topic)")
    if len(set(names)) != count:
        raise ScoreError(f"--candidates {path}: names {names} repeat; each plan needs its own")
    for k in range(count):
        _check_plan(path, names[k], poses[k], grippers[k])
    poses[..., 3, :] = (0.0, 0.0, 0.0, 1.0)  # within POSE_TOLERANCE: exact, as the model checks it
    return [Candidate(name=names[k], plan=Plan(stamp_ns=0, period_ns=round(period_s * 1e9),
                                               poses=poses[k],
                                               grippers=np.clip(grippers[k], 0.0, 1.0),
                                               received_s=0.0))
            for k in range(count)]


def _check_plan(path: Path, name: str, poses: npt.NDArray[np.float64],
                grippers: npt.NDArray[np.float64]) -> None:
    """One file plan: (arms, T, 4, 4) rigid transforms and (arms, T) openings in [0, 1]."""
    where = f"--candidates {path}: plan {name!r}"
    if not np.isfinite(poses).all() or not np.isfinite(grippers).all():
        raise ScoreError(f"{where} holds NaN or infinite values")
    try:
        check_rigid(poses, tolerance=POSE_TOLERANCE, what="poses")
    except PoseError as error:
        raise ScoreError(f"{where}: the poses are not rigid transforms ({error})") from error
    if (grippers < -GRIPPER_TOLERANCE).any() or (grippers > 1 + GRIPPER_TOLERANCE).any():
        raise ScoreError(f"{where}: gripper openings span [{grippers.min():.3f}, "
                         f"{grippers.max():.3f}]; expected [0, 1]")


def _restamp(plan: Plan, stamp: int) -> Plan:
    return Plan(stamp_ns=stamp, period_ns=plan.period_ns, poses=plan.poses,
                grippers=plan.grippers, received_s=0.0)
