"""`dreamx-phi eval`: the run that measures every figure with inputs and writes them atomically,
and its command line."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from dreamx_phi_ros.evaluation.candidates import (
    CandidateSet,
    candidate_figures,
    read_candidate_set,
)
from dreamx_phi_ros.evaluation.config import EvalConfig, EvalError
from dreamx_phi_ros.evaluation.frames import frame_quality, held_out_clips
from dreamx_phi_ros.evaluation.models import action_blind, load_model, with_teacher_sampler
from dreamx_phi_ros.evaluation.report import bars, contact_sheet, markdown, plot_psnr
from dreamx_phi_ros.folders import replace_folder
from dreamx_phi_ros.trained_on import frame_period_for, trained_on_of, warn_frame_period


def frame_periods(student: Any, student_path: Path, dataset: Path | None) -> dict[str, Any]:
    """The model's frame period and the held-out dataset's (1 / fps), warning where they differ;
    the candidate sets' are added as they are read."""
    trained_on = trained_on_of(student)
    periods: dict[str, Any] = {"model": frame_period_for(trained_on),
                               "dataset": None, "candidates": {}}
    if dataset is not None:
        info = dataset / "meta" / "info.json"
        try:
            fps = float(json.loads(info.read_text(encoding="utf-8"))["fps"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise EvalError(f"{info}: cannot read the dataset's fps ({exc})") from exc
        if not fps > 0:
            raise EvalError(f"{info}: fps = {fps}: expected a positive number")
        periods["dataset"] = 1.0 / fps
        warn_frame_period(trained_on, 1.0 / fps, what=f"dataset {dataset}",
                          model=str(student_path))
    return periods


def warn_not_held_out(cs: CandidateSet) -> None:
    """Warn when a candidate set starts from a seed outside the held-out range (a training
    seed's start state may have been seen in training, so its figures are not held-out ones)."""
    from dreamx_phi_ros.sim.dataset import HELD_OUT_SEEDS

    if cs.seed is None:
        print(f"warning: candidate set {cs.name} records no seed; it cannot be checked to be "
              "held out", file=sys.stderr)
    elif cs.seed not in HELD_OUT_SEEDS:
        print(f"warning: candidate set {cs.name} starts from seed {cs.seed}, outside the held-out "
              f"seeds {HELD_OUT_SEEDS.start}-{HELD_OUT_SEEDS.stop - 1}: its figures are not "
              "held-out figures", file=sys.stderr)


def _seed(text: object) -> int | None:
    """A recorded ``dreamx.seed`` as an integer; None when it is missing or not an integer."""
    try:
        return int(str(text)) if text is not None else None
    except ValueError:
        return None


def warn_dataset_not_held_out(dataset: Path, episodes: list[int]) -> None:
    """Warn when a clip comes from an episode whose bag's seed is outside the held-out range, or
    whose seed the dataset does not record (`meta/conversion.json`, the bags' ``custom_data``)."""
    from dreamx_phi_ros.lerobot.bag import custom_data
    from dreamx_phi_ros.sim.dataset import HELD_OUT_SEEDS, TRAIN_SEEDS

    try:
        report = json.loads((dataset / "meta/conversion.json").read_text(encoding="utf-8"))
        bag_of = {int(e["episode_index"]): str(e["bag"]) for e in report["episodes"]}
        recorded = {str(b["bag"]): b.get("custom_data", {}) for b in report["bags"]}
    except (OSError, ValueError, KeyError, TypeError):
        print(f"warning: {dataset} has no readable meta/conversion.json; its clips cannot be "
              "checked to be held out", file=sys.stderr)
        return
    unknown: list[str] = []
    outside: list[str] = []
    for episode in sorted(set(episodes)):
        bag = bag_of.get(episode, "")
        # datasets converted before the report held custom_data: the bag itself, where it is
        # (a relative path was relative to where the converter ran, often the dataset's parent)
        data = recorded.get(bag) or (custom_data(Path(bag)) or custom_data(dataset.parent / bag)
                                     if bag else {})
        seed = _seed(data.get("dreamx.seed") if isinstance(data, dict) else None)
        if seed is None:
            unknown.append(f"{episode}")
        elif seed not in HELD_OUT_SEEDS:
            kind = "a training seed" if seed in TRAIN_SEEDS else "neither training nor held out"
            outside.append(f"{episode} (seed {seed}, {kind})")
    if outside:
        print(f"warning: {dataset}: clips from episodes {', '.join(outside)}, outside the held-out "
              f"seeds {HELD_OUT_SEEDS.start}-{HELD_OUT_SEEDS.stop - 1}: their figures are not "
              "held-out figures", file=sys.stderr)
    if unknown:
        print(f"warning: {dataset}: episodes {', '.join(unknown)} record no seed; their clips "
              "cannot be checked to be held out", file=sys.stderr)


def evaluate(student_path: Path, out: Path, config: EvalConfig, *, teacher_path: Path | None,
             dataset: Path | None, candidates: list[Path], show_progress: bool = True,
             decoder: str = "full") -> dict[str, Any]:
    """Run every evaluation that has inputs and write the outputs into ``out`` atomically.
    ``decoder``: the student's ("full" or "tiny"), which the autoencoder bound and ceiling also
    decode with (they tell what the student's own pipeline can draw); the teacher's is the VAE's."""
    import torch

    if dataset is None and not candidates:
        raise EvalError("nothing to evaluate: give --dataset (held-out clips) and/or --candidates")
    seen: dict[Path, Path] = {}
    for bag in candidates:
        if bag.resolve() in seen:  # its pairs and its plan choice would count twice
            raise EvalError(f"candidate set {bag} is given twice (also as {seen[bag.resolve()]})")
        seen[bag.resolve()] = bag
    torch.manual_seed(config.seed)
    started = time.perf_counter()
    student = load_model(student_path, decoder)
    teacher = (with_teacher_sampler(load_model(teacher_path)) if teacher_path is not None
               else None)
    window = config.frames or student.max_frames
    for name, model in (("student", student), ("teacher", teacher)):
        if model is not None and window > model.max_frames:
            raise EvalError(f"frames = {window}: the {name} predicts at most max_frames = "
                            f"{model.max_frames}")
    results: dict[str, Any] = {"config": asdict(config), "student": str(student_path),
                               "teacher": str(teacher_path) if teacher_path else None,
                               "dataset": str(dataset) if dataset else None,
                               "candidates_bags": [str(c) for c in candidates],
                               "student_decoder": decoder,
                               "torch_threads": torch.get_num_threads()}
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        periods = frame_periods(student, student_path, dataset)
        results["frame_period_s"] = periods
        if dataset is not None:
            clips = held_out_clips(dataset, config, window)
            warn_dataset_not_held_out(dataset, [c.episode for c in clips])
            quality, sheet = frame_quality(student, teacher, action_blind(student), clips, config,
                                           show_progress)
            results["frame_quality"] = quality
            plot_psnr(quality, tmp / "psnr_vs_horizon.png")
            contact_sheet(sheet, tmp / "contact_sheet.png")
        if candidates:
            sets = [read_candidate_set(b, config.camera) for b in candidates]
            for cs in sets:
                periods["candidates"][cs.name] = cs.period_s
                warn_frame_period(trained_on_of(student), cs.period_s,
                                  what=f"candidate set {cs.name}", model=str(student_path))
                warn_not_held_out(cs)
            results["candidates"] = candidate_figures(student, sets, config, show_progress)
        results["bars"] = bars(results)
        results["seconds"] = time.perf_counter() - started
        (tmp / "results.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
        (tmp / "results.md").write_text(markdown(results), encoding="utf-8")
        replace_folder(tmp, out)  # earlier results stay until the new ones are in place
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--student", type=Path, default=None,
                        help="student checkpoint folder (default: the package's default model)")
    parser.add_argument("--teacher", type=Path, default=None, help="teacher checkpoint folder")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="held-out LeRobot dataset (frame-quality figures)")
    parser.add_argument("--candidates", type=Path, nargs="*", default=[],
                        help="held-out candidate-set bags (faithfulness and plan choice)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (replaced)")
    parser.add_argument("--clips", type=int, default=8)
    parser.add_argument("--clip-every", type=int, default=32)
    parser.add_argument("--teacher-steps", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--camera", default=None,
                        help="camera of the clips and candidate sets (default: the one the "
                             "student was trained on, `angle` where it records none)")
    parser.add_argument("--min-true-diff", type=float, default=2.0)
    parser.add_argument("--lookalike-psnr", type=float, default=30.0,
                        help="dB: candidates whose true frame T is this close to the goal count as "
                             "its look-alikes (plan-choice diagnostic, default 30)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames of the held-out clips and faithfulness rollouts (default: "
                             "the model's max_frames)")
    parser.add_argument("--choice-horizon", type=_horizon, default=None, metavar="{N,end}",
                        help="frames of the plan-choice rollouts: 'end' (default) = each set's "
                             "whole recorded future, chaining the model's windows; N = the "
                             "first N frames (the model's max_frames = one window)")
    parser.add_argument("--plan-poses", choices=("state", "action"), default=None,
                        help="the held-out clips' plan poses: measured (state) or commanded "
                             "(action); default: as the student was trained (state where it "
                             "records nothing)")
    parser.add_argument("--decoder", choices=("full", "tiny"), default="full",
                        help="the student's decoder: the VAE's (default) or the checkpoint's "
                             "tiny_decoder/ (the autoencoder rows then decode with it too)")
    parser.add_argument("--threads", type=int, default=0,
                        help="PyTorch CPU threads (default 0: PyTorch's own choice, "
                             "OMP_NUM_THREADS or one per core; 1 is faster on a shared CPU)")
    parser.add_argument("--no-progress", action="store_true")


def _horizon(text: str) -> int | None:
    if text == "end":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'end' or a number of frames") \
            from None


def run(args: argparse.Namespace) -> int:
    from dreamx_phi_ros import shipped
    from dreamx_phi_ros.trained_on import camera_of, plan_poses_of

    student = (Path(args.student) if args.student is not None
               else shipped.default_model("pass --student FOLDER"))
    for p in [student, args.teacher, args.dataset, *args.candidates]:
        if p is not None and not Path(p).exists():
            raise EvalError(f"{p} does not exist")
    if args.threads < 0:
        raise EvalError(f"--threads {args.threads}: expected 0 (PyTorch's default) or more")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    config = EvalConfig(clips=args.clips, clip_every=args.clip_every,
                        teacher_steps=args.teacher_steps, seed=args.seed,
                        camera=camera_of(student, args.camera),
                        min_true_diff=args.min_true_diff, lookalike_psnr=args.lookalike_psnr,
                        choice_horizon=args.choice_horizon, frames=args.frames,
                        plan_poses=plan_poses_of(student, args.plan_poses))
    results = evaluate(student, args.out, config, teacher_path=args.teacher,
                       dataset=args.dataset, candidates=list(args.candidates),
                       show_progress=not args.no_progress, decoder=args.decoder)
    print(markdown(results), end="")
    q = results.get("frame_quality", {})
    c = results.get("candidates", {})
    summary = [f"eval -> {args.out}"]
    if "student" in q:
        summary.append(f"student PSNR {q['student']['psnr_future_mean']:.2f} dB")
    if c and c.get("faithfulness") is not None:
        summary.append(f"faithfulness {100 * c['faithfulness']:.1f} %")
    summary.append(f"{results['seconds']:.0f} s")
    print(", ".join(summary))
    return 0
