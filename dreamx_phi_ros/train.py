"""`dreamx-phi train vae|teacher|distill`: train the world model on our LeRobot datasets.

    dreamx-phi train vae     --dataset DATA --config sim-small --out runs/vae
    dreamx-phi train teacher --dataset DATA --config sim-small --out runs/teacher \
        --init runs/vae/model
    dreamx-phi train distill --dataset DATA --config sim-small --out runs/student \
        --init runs/teacher/model
    torchrun --nproc_per_node 2 -m dreamx_phi_ros.cli train teacher ...   # data-parallel
    torchrun --nproc_per_node 8 -m dreamx_phi_ros.cli train teacher --parallel fsdp ...  # sharded

`--dataset synthetic:N` trains on N procedural clips instead (a smoke test of the pipeline).
Each run folder holds `run.json` (every hyper-parameter), `log.jsonl`, `cache/` (VAE latents,
encoded once), `checkpoints/` (resumable with `--resume`) and `model/`, the EMA weights as a
model checkpoint that `Predictor.from_checkpoint` and the node load.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import re
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dreamx_phi_ros.errors import DreamXError

STAGES = ("vae", "teacher", "distill")


class TrainCommandError(DreamXError):
    """The training command cannot run with these arguments or this dataset."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("stage", choices=STAGES, help="what to train")
    parser.add_argument("--dataset", required=True,
                        help="LeRobot dataset folder (v2.1 or v3.0), or synthetic:N")
    parser.add_argument("--config", default="sim-small",
                        help="model preset and its training recipe: tiny, sim-small or "
                             "wan2.2-ti2v-5b")
    parser.add_argument("--out", required=True, type=Path, help="run folder (created)")
    parser.add_argument("--init", type=Path, default=None,
                        help="model checkpoint to start from (required for distill: the teacher)")
    parser.add_argument("--resume", action="store_true",
                        help="continue exactly from the newest checkpoint in --out")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=None, help="global batch")
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--checkpoint-every", type=int, default=None)
    parser.add_argument("--eval-every", type=int, default=None)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default=None)
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if any)")
    parser.add_argument("--parallel", choices=("ddp", "fsdp"), default=None,
                        help="under torchrun: replicate (ddp) or shard (fsdp, teacher stage only) "
                             "the weights; default: the recipe's (fsdp for the 5B teacher)")
    parser.add_argument("--jepa-teacher", default=None,
                        help="'tiny' (default) or a local V-JEPA 2 folder (Hugging Face format)")
    parser.add_argument("--cameras", nargs="+", default=["angle"],
                        help="camera(s); several are concatenated side by side (multi-view)")
    parser.add_argument("--stride", type=int, default=1, help="dataset frames between clip frames")
    parser.add_argument("--frames", type=int, default=None,
                        help="clip length = the trained model's horizon T (4n + 1); default: the "
                             "--init model's max_frames, else the preset's. Another value than "
                             "the init's trains a longer (or shorter) window from it")
    parser.add_argument("--plan-gripper", choices=("action", "state"), default="action",
                        help="the plans' gripper openings: the commanded ones (default, what a "
                             "planner sends) or the measured finger opening (which reveals whether "
                             "a grasp holds; the models of rounds up to 13 and X were trained so)")
    parser.add_argument("--plan-poses", choices=("action", "state"), default="state",
                        help="the plans' TCP poses: the measured ones (default, as every shipped "
                             "model was trained) or the commanded ones (what a planner sends; the "
                             "measured arm shows a little of whether a grasp holds)")
    parser.add_argument("--motion-threshold", type=float, default=None,
                        help="drop clips whose mean frame change (0-255) is at most this")
    parser.add_argument("--action-agnostic", action="store_true",
                        help="ignore the plans (identity poses, g = 0): the pretraining pool")
    parser.add_argument("--vae-frames", type=int, default=None,
                        help="vae stage: train on random windows of this many frames (4n + 1) "
                             "of each clip (default: whole clips)")
    parser.add_argument("--vae-decoder-only", action="store_true",
                        help="vae stage: train the decoder only; the encoder and the --init "
                             "model's latent statistics stay, so the result can replace a trained "
                             "model's decoder (`dreamx-phi model with-vae`)")
    parser.add_argument("--vae-object-weight", type=float, default=None,
                        help="vae stage: weight of the reconstruction error over the object "
                             "mask's pixels, added to the whole frame's (default 0: off)")
    parser.add_argument("--warmup-steps", type=int, default=None,
                        help="learning-rate warm-up steps (default: the recipe's; sim-small: 500)")
    parser.add_argument("--decay-steps", type=int, default=None,
                        help="decay the learning rate linearly to zero over the last N steps "
                             "(default: the recipe's, 0 = constant); may be added on --resume")
    parser.add_argument("--ema-decay", type=float, default=None,
                        help="EMA decay of the exported weights (default: the recipe's; sim-small's "
                             "0.999 keeps most of the initial weights in a run of a few hundred "
                             "steps)")
    parser.add_argument("--gripper-lr-scale", type=float, default=None,
                        help="factor on the learning rate of the eq.-4 gripper adapters "
                             "(default 1: the common rate)")
    parser.add_argument("--jepa-weight", type=float, default=None,
                        help="weight of the V-JEPA alignment term (0 turns it off)")
    parser.add_argument("--lambda-mask", type=float, default=None,
                        help="teacher stage: lambda_m of eq. 7, the object tokens' weight in the "
                             "flow-matching loss against the background's (default: the recipe's, "
                             "3 for sim-small)")
    parser.add_argument("--real-guidance", type=float, default=None,
                        help="distill stage: action guidance of the real score, v_blind + W "
                             "(v - v_blind), with v_blind the teacher without its action branch "
                             "(default 1: off)")
    parser.add_argument("--pairs", type=int, default=None,
                        help="teacher stage: pairs of clips per batch that open on the same start "
                             "under different plans (bags of one seed recorded with `dreamx-phi "
                             "dataset --every-kind`), noised alike (default 0: none)")
    parser.add_argument("--pair-weight", type=float, default=None,
                        help="teacher stage: weight of the paired-plan term on those pairs, the "
                             "loss of the difference of their velocity errors (default 0: off)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace) -> Any:
    """The stage's recipe for ``--config`` with the command line's overrides (a `TrainConfig`)."""
    from model.trainer import recipe

    overrides: dict[str, Any] = {}
    for name in ("steps", "batch_size", "seed", "checkpoint_every", "eval_every", "precision",
                 "jepa_teacher", "motion_threshold", "parallel", "vae_frames",
                 "vae_object_weight", "pairs"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    if args.frames is not None:
        overrides["max_frames"] = args.frames
    if args.action_agnostic:
        overrides["action_agnostic"] = True
    if args.vae_decoder_only:
        overrides["vae_decoder_only"] = True
    config = recipe(args.stage, args.config, **overrides)
    optim = {name: getattr(args, name) for name in ("lr", "warmup_steps", "decay_steps",
                                                       "ema_decay", "gripper_lr_scale")
             if getattr(args, name) is not None}
    if optim:
        config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, **optim))
    if args.real_guidance is not None:
        config = dataclasses.replace(
            config, distill=dataclasses.replace(config.distill, real_guidance=args.real_guidance))
    if args.lambda_mask is not None:
        config = dataclasses.replace(
            config, fm=dataclasses.replace(config.fm, lambda_mask=args.lambda_mask))
    if args.pair_weight is not None:
        config = dataclasses.replace(
            config, fm=dataclasses.replace(config.fm, pair_weight=args.pair_weight))
    if args.jepa_weight is not None:
        config = dataclasses.replace(
            config, jepa=dataclasses.replace(config.jepa, weight=args.jepa_weight))
    return config


def run_init(args: argparse.Namespace) -> Path | None:
    """The model folder the run starts from: ``--init``, or on ``--resume`` without it the one
    the stopped run recorded (`model.train_checkpoint.resume_init` refuses another)."""
    if not args.resume:
        return None if args.init is None else Path(args.init)
    from model.train_checkpoint import resume_init, saved_run

    saved = saved_run(Path(args.out))
    init = args.init if saved is None else resume_init(saved, args.init)
    return None if init is None else Path(init)


def clip_frames(args: argparse.Namespace, preset_frames: int, init: Path | None) -> int:
    """Frames per training clip: ``--frames``, else the horizon of ``init`` (the run's model
    folder, :func:`run_init`), else the preset's (``preset_frames``)."""
    if args.frames is not None:
        return int(args.frames)
    if init is not None and (init / "config.json").is_file():
        from model.config import ModelConfig

        return ModelConfig.load_json(init / "config.json").max_frames
    return preset_frames


_EPISODE_NAME = re.compile(r"^(?P<start>.+_seed\d{5})_(?P<kind>[a-z_]+?)(?:_switched)?$")


def start_key(bag: str, start_s: float, start_frame: int) -> str | None:
    """The start a clip opens on, as the teacher's paired-plan term groups clips (``pair_keys``).

    The simulator's bags of one task, variant and seed (``<task>_<variant>_seed<NNNNN>_<kind>``,
    ``_switched`` appended for a mid-episode switch: `dreamx_phi_ros.sim.dataset.episode_name`)
    share their scene and initial state, so their clips that start at the same frame of the same
    episode start open on one start under different plans. None for a bag not named so.
    """
    match = _EPISODE_NAME.match(Path(bag).name)
    if match is None:
        return None
    return f"{match['start']}@{start_s:.3f}@{start_frame}"


def episode_kind(bag: str) -> str | None:
    """The kind of plan a simulator bag executed (``scripted``, ``early_close``, ...), from its
    name as :func:`start_key` reads it; None for a bag not named so."""
    match = _EPISODE_NAME.match(Path(bag).name)
    return None if match is None else match["kind"]


def dataset_digest(root: Path) -> str:
    """A cheap digest of a LeRobot dataset's content: its metadata files (``meta/info.json``, the
    episodes, tasks and conversion report) read whole, and the relative path and size of every
    data and video file. A dataset converted again, or another one in its place, digests
    otherwise; reading the frames is left to the cache build."""
    h = hashlib.sha256()
    meta = root / "meta"
    files = sorted(p for p in meta.rglob("*") if p.is_file())
    for path in files:
        h.update(f"{path.relative_to(root).as_posix()}\0".encode())
        h.update(path.read_bytes())
    for folder in ("data", "videos"):
        for path in sorted(p for p in (root / folder).rglob("*") if p.is_file()):
            h.update(f"{path.relative_to(root).as_posix()}\0{path.stat().st_size}\0".encode())
    return h.hexdigest()[:16]


def _resize(array: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    import cv2

    h, w = size
    if array.shape[1:3] == (h, w):
        return array
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    frames = [cv2.resize(f, (w, h), interpolation=interp) for f in array]
    return np.stack(frames)


class LeRobotClips:
    """Our LeRobot reader's clips as the trainer's `Clip`s, resized to the model's frame size."""

    def __init__(self, root: Path, *, frames: int, stride: int, cameras: list[str],
                 size: tuple[int, int],
                 plan_gripper: Literal["action", "state"] = "action",
                 plan_poses: Literal["action", "state"] = "state") -> None:
        try:
            from dreamx_phi_ros.lerobot.reader import ClipConfig, ClipReader
        except ImportError as exc:
            raise TrainCommandError(
                "this build has no LeRobot clip reader (dreamx_phi_ros.lerobot.reader); use "
                "--dataset synthetic:N or install the converter"
            ) from exc
        self.reader: Any = ClipReader(root, ClipConfig(frames=frames, stride=stride,
                                                       plan_gripper=plan_gripper,
                                                       plan_poses=plan_poses))
        self.cameras, self.size = cameras, size
        from model.config import TrainedOnConfig

        self.trained_on = TrainedOnConfig(cameras=tuple(cameras), plan_poses=plan_poses,
                                          plan_gripper=plan_gripper,
                                          frame_period_s=stride / self.reader.fps)
        """What the trained model records of how these clips were read (its config's
        ``trained_on``), so that evaluation and scoring read their inputs the same way."""
        self.root = Path(root).resolve()
        """The dataset folder, resolved (views of one dataset share it)."""
        key: dict[str, Any] = {"dataset": str(self.root), "content": dataset_digest(self.root),
                               "stride": stride, "cameras": cameras, "size": list(size),
                               "plan_gripper": plan_gripper, "plan_poses": plan_poses}
        self.cache_key = json.dumps(key)
        """What besides the clip count decides the clips' content: the dataset (its folder and a
        digest of its files) and how it is read. The trainer's latent cache fingerprint includes
        it, so a cache of another dataset, other cameras or grippers is not reused."""
        have = set(self.reader.video_keys)
        missing = [c for c in cameras if f"observation.images.{c}" not in have]
        if missing:
            raise TrainCommandError(
                f"{root}: no RGB video for camera(s) {missing}; the dataset has {sorted(have)}"
            )

    def __len__(self) -> int:
        return len(self.reader)

    def episodes(self) -> list[int]:
        return self.reader.clip_episodes()

    def pair_keys(self) -> list[str | None]:
        """Each clip's :func:`start_key`, from the converter's report of which bag gave which
        episode (``meta/conversion.json``)."""
        return [None if src is None else start_key(*src) for src in self.clip_sources()]

    def clip_sources(self) -> list[tuple[str, float, int] | None]:
        """Each clip's bag, the bag time its episode starts at and the clip's first frame, from
        the converter's report (``meta/conversion.json``); None for an episode it does not list."""
        report = self.reader.root / "meta/conversion.json"
        if not report.is_file():
            raise TrainCommandError(
                f"{report}: missing; pairs of clips need the converter's report to tell which "
                "episodes share a start")
        try:
            listed = json.loads(report.read_text(encoding="utf-8"))["episodes"]
            bags = {int(e["episode_index"]): (str(e["bag"]), float(e.get("start_s", 0.0)))
                    for e in listed}
        except (ValueError, KeyError, TypeError) as exc:
            raise TrainCommandError(f"{report}: unreadable episode list ({exc})") from exc
        sources: list[tuple[str, float, int] | None] = []
        for e, start in self.reader.clip_starts():
            found = bags.get(int(self.reader.episodes[e]["episode_index"]))
            sources.append(None if found is None else (found[0], found[1], int(start)))
        return sources

    def __getitem__(self, index: int) -> Any:
        from model.data import Clip, concat_views

        raw = self.reader[index]

        def views(kind: str) -> list[np.ndarray] | None:
            keys = [f"observation.{kind}.{c}" for c in self.cameras]
            if not all(k in raw for k in keys):
                return None
            return [raw[k] for k in keys]

        rgb = views("images")
        if rgb is None:
            raise TrainCommandError(f"clip {index} has no RGB frames for {self.cameras}")
        frames = _resize(concat_views(rgb), self.size, nearest=False)
        mask_views, depth_views = views("mask"), views("depth")
        mask = depth = None
        if mask_views is not None:
            joined = np.concatenate(mask_views, axis=2).astype(np.uint8)
            mask = _resize(joined, self.size, nearest=True).astype(bool)
        if depth_views is not None:
            joined_d = np.concatenate(depth_views, axis=2).astype(np.float32)
            depth = _resize(joined_d, self.size, nearest=True)
        return Clip(frames=np.ascontiguousarray(frames), instruction=str(raw["task"]),
                    episode=int(raw["episode_index"]), poses=raw["plan.poses"],
                    grippers=raw["plan.grippers"], mask=mask, depth=depth)


def run(args: argparse.Namespace) -> int:
    from model.config import preset
    from model.data import SyntheticClips
    from model.errors import ModelError
    from model.train_errors import TrainingError
    from model.trainer import train

    try:
        mc = preset(args.config)
        config = config_from_args(args)
        init = run_init(args)
        frames = clip_frames(args, mc.max_frames, init)
        episodes = pair_keys = None
        if str(args.dataset).startswith("synthetic:"):
            tail = str(args.dataset).split(":", 1)[1]
            if not tail.isdigit() or int(tail) < 1:
                raise TrainCommandError(
                    f"--dataset {args.dataset}: expected synthetic:N with N >= 1 clips")
            count = int(tail)
            source: Any = SyntheticClips(count, frames=frames, height=mc.height,
                                         width=mc.width)
        else:
            root = Path(args.dataset)
            if not (root / "meta" / "info.json").exists():
                raise TrainCommandError(
                    f"--dataset {root}: no meta/info.json; expected a LeRobot dataset folder "
                    "written by `dreamx-phi convert`, or synthetic:N"
                )
            source = LeRobotClips(root, frames=frames - 1, stride=args.stride,
                                  cameras=list(args.cameras), size=(mc.height, mc.width),
                                  plan_gripper=args.plan_gripper, plan_poses=args.plan_poses)
            episodes = source.episodes()
            if not len(source):
                raise TrainCommandError(f"--dataset {root}: no clip of {frames} frames")
            if config.pairs:
                pair_keys = source.pair_keys()
        train(config, source, args.out, init=init, resume=args.resume, device=args.device,
              show_progress=not args.no_progress, episodes=episodes, pair_keys=pair_keys)
    except (TrainingError, ModelError) as exc:
        raise TrainCommandError(str(exc)) from exc
    return 0
