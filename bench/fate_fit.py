"""Does a model draw an object's fate on the clips it was trained on, and on unseen seeds?

    python -m bench.fate_fit --model runs/teacherL_model --dataset data/ds_pairs \
        [--every 8] [--start-range 8 40] [--kinds early_close late_close] [--steps 10] [--threads 2]

`dreamx-phi dataset --every-kind` records each seed once under every kind of plan, so the clips
of one seed that open on the same frame share their start, and `early_close` / `late_close`
share the scripted poses as commanded: the gripper command alone decides whether the object goes
with the arm. (The measured poses, which the plans take unless ``--plan-poses action``, part
by a few centimetres once one grasp holds and the other does not.) For each clip of a kind in
``--kinds`` and the `scripted` clip of its start (clip starts every ``--every`` frames, one
model window long), the bench takes the *fate region* at the
window's last frame (the pixels where the two clips' true frames differ by more than
``--threshold`` grey levels, RGB summed, as `bench.fate_difference` does) and prints the mean
difference there between the two clips' true frames (`true`), their drawings by the model's
autoencoder (`vae`) and the model's one-window predictions, each from its own clip's first frame
(`pred`); outside the region the same figure says how much of a difference is noise. The rows
are per task, kind and start frame, with the same mean difference between the two clips' true
*first* frames over that region (`first`): where it is already large the prediction need only
carry a difference on, where it is near 0 the gripper command must make it. Run on the dataset a
teacher trained on, `pred / vae` says whether it fits the fate at all; on seeds it never saw,
whether what it fitted carries over.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from bench import require_paths


def paired_starts(sources: Sequence[tuple[str, float, int] | None], every: int,
                  start_range: tuple[int, int | None], kinds: Sequence[str]
                  ) -> dict[str, dict[str, int]]:
    """Start key -> kind of plan -> clip index, for the starts (every ``every``-th frame, within
    ``start_range``) that have a `scripted` clip and a clip of one of ``kinds``; ``sources`` as
    `LeRobotClips.clip_sources` gives them, in key order."""
    from dreamx_phi_ros.train import episode_kind, start_key

    first, last = start_range
    starts: dict[str, dict[str, int]] = {}
    for i, src in enumerate(sources):
        if src is None or src[2] % every or src[2] < first or (last is not None and src[2] > last):
            continue
        key, kind = start_key(*src), episode_kind(src[0])
        if key is not None and kind is not None:
            starts.setdefault(key, {})[kind] = i
    return {key: found for key, found in sorted(starts.items())
            if "scripted" in found and any(k in found for k in kinds)}


def main(argv: list[str] | None = None) -> int:
    from bench.fate_difference import add_region_arguments, fate_region, region_difference
    from dreamx_phi_ros.evaluation.models import load_model, vae_reconstruction
    from dreamx_phi_ros.lerobot.errors import DatasetError
    from dreamx_phi_ros.train import LeRobotClips, TrainCommandError
    from model.data import Clip

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="model checkpoint folder")
    parser.add_argument("--dataset", type=Path, required=True,
                        help="LeRobot dataset converted from `dreamx-phi dataset --every-kind` bags")
    parser.add_argument("--camera", default=None,
                        help="default: the camera the model was trained on (angle if none)")
    parser.add_argument("--every", type=int, default=8,
                        help="clip starts every N frames of each episode (default 8)")
    parser.add_argument("--start-range", type=int, nargs=2, default=None,
                        metavar=("FIRST", "LAST"),
                        help="only clips whose first frame is from FIRST to LAST (default: all)")
    parser.add_argument("--plan-poses", choices=("action", "state"), default=None,
                        help="the plans' TCP poses, as the model was trained (`--plan-poses` of "
                             "train-subset): measured (default) or commanded")
    parser.add_argument("--kinds", nargs="+", default=["early_close", "late_close"],
                        help="kinds compared with the scripted clip of their start")
    add_region_arguments(parser, "a pair")
    from dreamx_phi_ros.trained_on import camera_of, plan_poses_of

    args = parser.parse_args(argv)
    require_paths(parser, model=args.model, dataset=args.dataset)
    args.camera = camera_of(args.model, args.camera)
    args.plan_poses = plan_poses_of(args.model, args.plan_poses)
    if args.every < 1:
        parser.error(f"--every {args.every}: expected an int >= 1")
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps {args.steps}: expected an int >= 1")
    first, last = args.start_range if args.start_range is not None else (0, None)
    if last is not None and not 0 <= first <= last:
        parser.error(f"--start-range {first} {last}: expected 0 <= FIRST <= LAST")
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    try:
        clips = LeRobotClips(args.dataset, frames=model.max_frames - 1, stride=1,
                             cameras=[args.camera], size=model.image_size,
                             plan_poses=args.plan_poses)
        sources = clips.clip_sources()
    except (TrainCommandError, DatasetError) as exc:
        parser.error(str(exc))

    def drawn(c: Clip) -> tuple[np.ndarray, np.ndarray]:
        """The clip's last frame as the autoencoder draws it and as the model predicts it."""
        pred = model.predict(c.frames[0], c.instruction, c.poses, c.grippers,
                             seed=args.seed, steps=args.steps)
        return vae_reconstruction(model, c.frames)[-1], pred[-1]

    rows: list[tuple[str, str, int, float, int, float, float, float, float, float]] = []
    for key, kinds in paired_starts(sources, args.every, (first, last), args.kinds).items():
        wanted = [k for k in args.kinds if k in kinds]
        ref = clips[kinds["scripted"]]
        others = {k: clips[kinds[k]] for k in wanted}
        regions = {k: fate_region(c.frames[-1], ref.frames[-1], args.threshold)
                   for k, c in others.items()}
        others = {k: c for k, c in others.items() if regions[k].sum() >= args.min_pixels}
        if not others:
            continue
        ref_vae, ref_pred = drawn(ref)
        for kind, clip in others.items():
            region = regions[kind]
            vae, pred = drawn(clip)
            opening, _ = region_difference(clip.frames[0], ref.frames[0], region)
            t_in, _ = region_difference(clip.frames[-1], ref.frames[-1], region)
            v_in, v_out = region_difference(vae, ref_vae, region)
            p_in, p_out = region_difference(pred, ref_pred, region)
            task = key.split("@")[0].rsplit("_", 2)[0]  # <task>_<variant>_seed<NNNNN>@...
            rows.append((task, kind, int(key.rsplit("@", 1)[1]), opening, int(region.sum()),
                         t_in, v_in, v_out, p_in, p_out))
            print(f"{key} {kind}: region {int(region.sum())} px, first frames {opening:.1f}, "
                  f"true {t_in:.1f}, vae {v_in:.1f} / {v_out:.1f}, pred {p_in:.1f} / "
                  f"{p_out:.1f}", flush=True)
    if not rows:
        print(f"{args.dataset}: no start with a scripted clip and one of {args.kinds} whose last "
              f"frames differ in {args.min_pixels} pixels or more")
        return 1
    print("\nmean |difference| from the scripted clip inside the fate region of the window's "
          "last frame, grey levels summed over RGB (vae, pred: inside / outside the region)")
    print(f"{'task':>13} {'kind':>11} {'start':>5} {'n':>3} {'px':>4} {'first':>6} {'true':>6} "
          f"{'vae':>13} {'pred':>13} {'pred / vae':>10}")
    groups = sorted({(r[0], r[1]) for r in rows})
    for task, kind in groups:
        for at in [*sorted({r[2] for r in rows if r[:2] == (task, kind)}), None]:
            sel = [r[3:] for r in rows if r[:2] == (task, kind) and at in (None, r[2])]
            m = np.mean(sel, axis=0)
            label = "all" if at is None else str(at)
            print(f"{task:>13} {kind:>11} {label:>5} {len(sel):>3} {m[1]:>4.0f} {m[0]:>6.1f} "
                  f"{m[2]:>6.1f} {m[3]:>6.1f} / {m[4]:<4.1f} {m[5]:>6.1f} / {m[6]:<4.1f} "
                  f"{m[5] / m[3]:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
