"""Does the predicted object move when, and only when, the true one does? One window at a time.

    python -m bench.object_following --model dreamx_phi_ros/default_model \
        --candidates data/cands_heldout/*/

Plan choice (``dreamx-phi eval``) separates plans that end with the same arm pose and differ in
where the object is (a grasp that holds vs one that misses). This bench asks the model that
question without chaining: for every candidate and every window start s = 0, T-1, 2(T-1), ...
(the chain's windows), it predicts frames s..s+T-1 from the candidate's *true* frame s and its
plan, and finds the red object (the cube of ``transfer_cube``, the peg of ``insertion``; the
simulator never paints distractors red) as the centroid of the pixels whose red exceeds green
and blue by ``--red-margin``, in true frames s and s+T-1 and in predicted frames s and s+T-1
(the predicted frame s is the decoded observation, so the autoencoder's offset of the object
cancels from the predicted displacement).

Windows are split by the true object's displacement: *moves* (over ``--still-px`` pixels) and
*rests*. It prints, per class, how far the true and predicted objects moved (pixels at the
model's resolution), the predicted end's distance from the true end, and the share of windows
whose prediction moved the object over ``--still-px``: near 100 % for *moves* and near 0 % for
*rests* is a model that knows when the object goes with the gripper. Windows where the object
is not found (fewer than ``--min-px`` red pixels in a true frame) are counted apart; so are
predictions without it in their first or last frame (the object lost). ``--chained`` adds the
same figures for the chained prediction's windows (``dreamx_phi_ros.predictor.chain``), whose
first frame is the previous window's prediction rather than the truth. ``--by-kind`` splits every
row by the candidate's plan kind (``nominal``, ``early_close``, ...), so that a kind whose true
object rests while its prediction moves it (a grasp that misses, predicted as one that holds)
stands out from the windows where nothing happens. The *autoencoder* rows
measure the true window encoded and decoded by the model's VAE the same way: the floor that
blur and the red threshold put under a prediction's displacement.
"""

from __future__ import annotations

import argparse

import numpy as np
import numpy.typing as npt
import torch

from bench import add_model_arguments, positive_int, require_paths


def red_centroid(frame: npt.NDArray[np.uint8], margin: int, min_px: int) -> npt.NDArray[np.float64] | None:
    """(row, col) of the pixels whose red exceeds green and blue by ``margin``, or None."""
    v = frame.astype(np.int16)
    mask = (v[..., 0] - np.maximum(v[..., 1], v[..., 2])) > margin
    if int(mask.sum()) < min_px:
        return None
    rows, cols = np.nonzero(mask)
    return np.array([rows.mean(), cols.mean()])


def main(argv: list[str] | None = None) -> int:
    from dreamx_phi_ros.evaluation.candidates import read_candidate_set
    from dreamx_phi_ros.evaluation.metrics import fit_frames
    from dreamx_phi_ros.evaluation.models import load_model, vae_reconstruction
    from dreamx_phi_ros.predictor.chain import chain_windows, predict_chained

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(parser)
    parser.add_argument("--red-margin", type=int, default=40)
    parser.add_argument("--min-px", type=positive_int, default=3)
    parser.add_argument("--still-px", type=float, default=3.0)
    parser.add_argument("--chained", action="store_true", help="also score the chained prediction")
    parser.add_argument("--by-kind", action="store_true",
                        help="split the rows by the candidate's plan kind")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="sampling steps (default: the checkpoint's sampler; e.g. 20 to look "
                             "at a teacher quickly)")
    parser.add_argument("--threads", type=positive_int, default=1)
    from dreamx_phi_ros.trained_on import camera_of

    args = parser.parse_args(argv)
    require_paths(parser, model=args.model, candidates=args.candidates)
    args.camera = camera_of(args.model, args.camera)
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    T, size = model.max_frames, model.image_size

    def find(frame: npt.NDArray[np.uint8]) -> npt.NDArray[np.float64] | None:
        return red_centroid(frame, args.red_margin, args.min_px)

    # class -> list of (true displacement, predicted displacement, end error); None = object lost
    stats: dict[str, list[tuple[float, float, float] | None]] = {}
    unseen = 0
    for bag in args.candidates:
        cs = read_candidate_set(bag, args.camera)
        n = min(cs.poses.shape[2], cs.frames.shape[1])
        true = np.stack([fit_frames(v[:n], size) for v in cs.frames])
        chained = None
        if args.chained:
            chained = predict_chained(model, fit_frames(cs.frame[None], size)[0], cs.instruction,
                                      cs.poses[:, :, :n], cs.grippers[:, :, :n], seed=args.seed,
                                      steps=args.steps)
        for start, stop in chain_windows(n, T):
            if stop - start < 2:
                continue
            for k in range(len(cs.kinds)):
                a, b = find(true[k, start]), find(true[k, stop - 1])
                if a is None or b is None:
                    unseen += 1
                    continue
                pred = model.predict_many(true[k, start], cs.instruction,
                                          cs.poses[k:k + 1, :, start:stop],
                                          cs.grippers[k:k + 1, :, start:stop], seed=args.seed,
                                          steps=args.steps)[0]
                moved = float(np.linalg.norm(b - a))
                cls = "moves" if moved > args.still_px else "rests"
                recon = vae_reconstruction(model, true[k, start:stop])
                ends = [("one window", pred[0], pred[-1]), ("autoencoder", recon[0], recon[-1])]
                if chained is not None:
                    ends.append(("chained", chained[k, start], chained[k, stop - 1]))
                kind = f" {cs.kinds[k]}" if args.by_kind else ""
                for label, first, last in ends:
                    p0, p1 = find(first), find(last)
                    stats.setdefault(f"{cls:5s}{kind} {label}", []).append(
                        None if p0 is None or p1 is None
                        else (moved, float(np.linalg.norm(p1 - p0)), float(np.linalg.norm(p1 - b))))
        print(f"{cs.name}: done", flush=True)

    print(f"\nobject displacement over a window (px at {size[0]}x{size[1]}); still = "
          f"<= {args.still_px} px")
    width = max([22, *map(len, stats)])
    print(f"{'windows':{width}s} {'n':>4s} {'lost':>5s} {'true px':>8s} {'pred px':>8s} "
          f"{'end err':>8s} {'pred moved':>10s}")
    for name in sorted(stats):
        rows = stats[name]
        found = np.array([r for r in rows if r is not None], dtype=np.float64).reshape(-1, 3)
        if not len(found):
            print(f"{name:{width}s} {len(rows):4d} {len(rows):5d}")
            continue
        share = float((found[:, 1] > args.still_px).mean())
        print(f"{name:{width}s} {len(rows):4d} {len(rows) - len(found):5d} {found[:, 0].mean():8.1f} "
              f"{found[:, 1].mean():8.1f} {found[:, 2].mean():8.1f} {100 * share:9.1f}%")
    print(f"windows without the object in a true frame: {unseen}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
