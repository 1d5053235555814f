"""`dreamx-phi train-subset`: `dreamx-phi train` on every N-th clip of a dataset.

Our reader cuts a clip at every frame of an episode (an 8 s episode at 10 fps gives 65 clips of 17
frames, overlapping by up to 16 frames). Encoding all of them into the latent cache dominates a CPU
run, so this command keeps the clips that start at frames 0, N, 2N, ... of each episode and then
runs the trainer exactly as `dreamx-phi train` does (same options, same run folder, `--resume`);
`--max-clips M` then keeps M of those, evenly spread (so every episode keeps some).
`--start-range A B` keeps only the starts from frame A to frame B, for a run that looks at one
part of the tasks (the frames where a grasp is decided, say). `--pair-start-range A B` keeps
every clip but draws the teacher's `--pairs` only from clips that start from frame A to frame B,
so each batch holds pairs of one part of the tasks and, in its other rows, clips of all of it.

Episodes that follow one scripted timeline put every kept window at the same times of it: at
`--clip-every 16` and 10 fps the windows start at 0, 1.6, 3.2 ... s, so in the simulator's
transfer task the window of the lift (3.4-4.0 s) always opens with the grasp (2.6-3.4 s) nearly
shut, and the clips never show a close deciding whether the cube rises.
`--stagger` gives episode e the phase e mod N instead (starts e mod N, e mod N + N, ...), for
about the same number of clips. The teacher's `--pairs` needs clips of a seed's episodes that
open on the same frame, which phase 0 keeps and `--stagger` (or a `--max-clips` spread) mostly
does not; the trainer refuses a run whose clips form no pair.
`--mix DATASET CAMERA` adds the clips of another dataset (or of another camera of the same one),
cut the same way, to the pool the batches are drawn from: one model trained on several views.
Views of one dataset share its episodes, so a held-out episode is held out in every view.

    dreamx-phi train-subset teacher --clip-every 16 --dataset DATA --config sim-small --out RUN
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from dreamx_phi_ros.train import (
    LeRobotClips,
    TrainCommandError,
    clip_frames,
    config_from_args,
    run_init,
)
from dreamx_phi_ros.train import add_arguments as _train_arguments


class EveryNthClip:
    """The clips of ``source`` whose start frame within their episode is a multiple of ``every``.

    With ``stagger``, the start frames of the episode at position e are e mod ``every`` plus a
    multiple of ``every``: each episode keeps one phase, and the phases cycle over the episodes.
    With ``start_range`` (first, last), only start frames from first to last are kept; with
    ``pair_start_range``, all are kept but only those starts keep their pair keys.
    """

    def __init__(self, source: LeRobotClips, every: int, max_clips: int | None = None,
                 stagger: bool = False, start_range: tuple[int, int] | None = None,
                 pair_start_range: tuple[int, int] | None = None) -> None:
        starts = source.reader.clip_starts()
        first, last = start_range if start_range is not None else (0, None)
        self.source = source
        self.trained_on = getattr(source, "trained_on", None)
        self.root: Path | None = getattr(source, "root", None)
        """The dataset folder (resolved) the clips come from; None for a source that names none."""
        self.rows = [i for i, (e, start) in enumerate(starts)
                     if start % every == (e % every if stagger else 0)
                     and first <= start and (last is None or start <= last)]
        if max_clips is not None and len(self.rows) > max_clips:
            picks = np.linspace(0, len(self.rows) - 1, max_clips).round().astype(int)
            self.rows = [self.rows[k] for k in dict.fromkeys(picks.tolist())]
        self.episode_ids = [int(starts[i][0]) for i in self.rows]
        self.start_frames = [int(starts[i][1]) for i in self.rows]
        self.pair_start_range = pair_start_range
        # The trainer's latent cache is keyed by the clip count, not by which clips: name them,
        # so two subsets of the same size (another N, phase or cap) never share a cache.
        rows = hashlib.sha256(json.dumps(self.rows).encode()).hexdigest()[:16]
        self.cache_key = json.dumps({"source": source.cache_key, "rows": rows})

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index: int) -> Any:
        return self.source[self.rows[index]]

    def episodes(self) -> list[int]:
        return list(self.episode_ids)

    def pair_keys(self) -> list[str | None]:
        keys = self.source.pair_keys()
        if self.pair_start_range is None:
            return [keys[i] for i in self.rows]
        first, last = self.pair_start_range
        return [keys[i] if first <= start <= last else None
                for i, start in zip(self.rows, self.start_frames, strict=True)]


class MixedClips:
    """Several clip sources as one: source k's clips follow those of sources 0..k-1.

    Every source is one dataset read through one view (``--dataset`` and ``--cameras``, then each
    ``--mix DATASET CAMERA``), so a batch mixes views of the scenes. Episode ids are made distinct
    across datasets (the k-th distinct dataset folder adds ``k * EPISODE_STRIDE``) and shared by
    the views of one dataset, so the held-out split keeps a held-out episode out of training in
    every view. Pair keys stay within a source: a pair is two plans from one start seen from one
    camera.
    """

    EPISODE_STRIDE = 1 << 32

    def __init__(self, sources: list[EveryNthClip]) -> None:
        if not sources:
            raise TrainCommandError("no clip source to mix")
        from model.config import TrainedOnConfig

        records: list[TrainedOnConfig] = []
        for k, s in enumerate(sources):
            if not isinstance(s.trained_on, TrainedOnConfig):
                raise TrainCommandError(f"clip source {k} does not say how its clips were read")
            records.append(s.trained_on)
        first = records[0]
        for k, record in enumerate(records[1:], start=1):
            for name in ("plan_poses", "plan_gripper", "frame_period_s"):
                if getattr(record, name) != getattr(first, name):
                    raise TrainCommandError(
                        f"--mix source {k}: its clips have {name} = {getattr(record, name)!r}, "
                        f"the --dataset's {getattr(first, name)!r}; mixed clips must be read alike")
        main = tuple(first.cameras)
        mixed = tuple(dict.fromkeys(c for r in records[1:] for c in r.cameras if c not in main))
        self.trained_on = dataclasses.replace(first, mixed_cameras=mixed)
        self.sources = sources
        self.offsets = np.cumsum([0] + [len(s) for s in sources]).tolist()
        # One dataset, one episode numbering: key the sources by folder (a source that names
        # none is a dataset of its own).
        datasets = [s.root if s.root is not None else k for k, s in enumerate(sources)]
        first_seen = list(dict.fromkeys(datasets))
        self.episode_offsets = [first_seen.index(d) * self.EPISODE_STRIDE for d in datasets]
        self.cache_key = json.dumps([s.cache_key for s in sources])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _locate(self, index: int) -> tuple[int, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"clip {index} of {len(self)}")
        k = int(np.searchsorted(self.offsets, index, side="right")) - 1
        return k, index - int(self.offsets[k])

    def __getitem__(self, index: int) -> Any:
        k, i = self._locate(index)
        clip = self.sources[k][i]
        return dataclasses.replace(clip, episode=clip.episode + self.episode_offsets[k])

    def episodes(self) -> list[int]:
        return [e + self.episode_offsets[k] for k, s in enumerate(self.sources)
                for e in s.episodes()]

    def pair_keys(self) -> list[str | None]:
        return [None if key is None else (key if k == 0 else f"{k}|{key}")
                for k, s in enumerate(self.sources) for key in s.pair_keys()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _train_arguments(parser)
    parser.add_argument("--clip-every", type=int, default=16,
                        help="keep clips starting at every N-th frame of an episode (default 16)")
    parser.add_argument("--max-clips", type=int, default=None,
                        help="then keep at most this many, evenly spread over the dataset")
    parser.add_argument("--stagger", action="store_true",
                        help="episode e keeps the starts e mod N + k N instead of k N, so the "
                             "windows do not all begin at the same times of the episodes")
    parser.add_argument("--start-range", type=int, nargs=2, default=None,
                        metavar=("FIRST", "LAST"),
                        help="keep only clips whose first frame is from FIRST to LAST of its "
                             "episode (default: all)")
    parser.add_argument("--mix", nargs=2, action="append", default=[],
                        metavar=("DATASET", "CAMERA"),
                        help="also train on DATASET's clips from camera CAMERA, cut as the "
                             "--dataset's are (the same --clip-every, --max-clips, --start-range "
                             "and plan options); its clips join the pool every batch is drawn from. "
                             "Repeatable")
    parser.add_argument("--pair-start-range", type=int, nargs=2, default=None,
                        metavar=("FIRST", "LAST"),
                        help="teacher stage: draw --pairs only from clips whose first frame is "
                             "from FIRST to LAST; the other rows of a batch still come from "
                             "every kept clip (default: pairs from any start)")


def _frame_range(flag: str, value: list[int] | None) -> tuple[int, int] | None:
    """A (FIRST, LAST) option as a tuple, refused by name unless 0 <= FIRST <= LAST."""
    if value is None:
        return None
    first, last = int(value[0]), int(value[1])
    if not 0 <= first <= last:
        raise TrainCommandError(f"{flag} {first} {last}: expected 0 <= FIRST <= LAST")
    return first, last


def run(args: argparse.Namespace) -> int:
    from model.config import preset
    from model.errors import ModelError
    from model.train_errors import TrainingError
    from model.trainer import train

    if args.clip_every < 1:
        raise TrainCommandError(f"--clip-every {args.clip_every}: expected an int >= 1")
    if args.max_clips is not None and args.max_clips < 1:
        raise TrainCommandError(f"--max-clips {args.max_clips}: expected an int >= 1")
    start_range = _frame_range("--start-range", args.start_range)
    pair_start_range = _frame_range("--pair-start-range", args.pair_start_range)
    if pair_start_range is not None and not args.pairs:
        raise TrainCommandError("--pair-start-range without --pairs N: it only chooses where "
                                "the teacher's pairs are drawn from")
    if args.mix and len(args.cameras) != 1:
        raise TrainCommandError(f"--mix with --cameras {' '.join(args.cameras)}: mixed clips are "
                                "single views, so the --dataset's must be one view too")
    datasets = [(Path(args.dataset), list(args.cameras), "--dataset")]
    datasets += [(Path(d), [c], "--mix") for d, c in args.mix]
    for root, _, flag in datasets:
        if not (root / "meta" / "info.json").exists():
            raise TrainCommandError(f"{flag} {root}: no meta/info.json; expected a LeRobot "
                                    "dataset")
    try:
        mc = preset(args.config)
        config = config_from_args(args)
        init = run_init(args)
        frames = clip_frames(args, mc.max_frames, init)
        subsets: list[EveryNthClip] = []
        total = 0
        for root, cameras, flag in datasets:
            full = LeRobotClips(root, frames=frames - 1, stride=args.stride, cameras=cameras,
                                size=(mc.height, mc.width), plan_gripper=args.plan_gripper,
                                plan_poses=args.plan_poses)
            subset = EveryNthClip(full, args.clip_every, args.max_clips, stagger=args.stagger,
                                  start_range=start_range, pair_start_range=pair_start_range)
            if not len(subset):
                within = ("" if start_range is None
                          else f" starting at frames {start_range[0]}-{start_range[1]}")
                raise TrainCommandError(f"{flag} {root}: no clip of {frames} frames{within}")
            subsets.append(subset)
            total += len(full)
        source: EveryNthClip | MixedClips = subsets[0] if len(subsets) == 1 else MixedClips(subsets)
        phase = "staggered phases" if args.stagger else "phase 0"
        within = "" if start_range is None else f", frames {start_range[0]}-{start_range[1]}"
        views = "" if len(subsets) == 1 else f" from {len(subsets)} dataset views"
        print(f"train-subset: {len(source)} of {total} clips{views} "
              f"(every {args.clip_every}th start, {phase}{within})")
        train(config, source, args.out, init=init, resume=args.resume, device=args.device,
              show_progress=not args.no_progress, episodes=source.episodes(),
              pair_keys=source.pair_keys() if config.pairs else None)
    except (TrainingError, ModelError) as exc:
        raise TrainCommandError(str(exc)) from exc
    return 0
