"""Predictions past the model's horizon, by chaining windows of ``max_frames`` frames.

The model predicts T = ``max_frames`` frames (pose 0 = the observation's time) from one
observation. A plan of N > T poses is predicted in W = ceil((N - 1) / (T - 1)) windows: window w
starts at pose s_w = w (T - 1), takes poses s_w .. min(s_w + T, N) - 1 of the plan, and its
observation is the frame that window w - 1 predicted for pose s_w (window 0: the real
observation). Consecutive windows share that frame, so the output is window 0's frames followed by
frames 1.. of every later window: N frames, frame k at pose k's time, as for one window.

This is not part of the paper (its rollouts are one window long); it is how the scorer and the
evaluation look past 1.6 s. Errors compound: a window sees one frame of the past (the model has no
longer context), so whatever the previous window got wrong is the next one's ground truth.

Window w samples with ``seed + w``. Window 0 runs the K plans as one batch (they share the
observation); later windows run one plan at a time (each continues its own prediction), so the
cost is about W times one window's for each plan.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.predictor.api import PredictorLike

__all__ = ["chain_windows", "predict_chained"]


def chain_windows(num_poses: int, window: int) -> list[tuple[int, int]]:
    """[start, stop) pose ranges of the windows that cover ``num_poses`` poses (see the module
    docstring); consecutive ranges share one pose."""
    if num_poses < 1:
        raise DreamXError(f"num_poses = {num_poses}: expected at least one pose")
    if window < 1 or (window < 2 and num_poses > window):
        raise DreamXError(f"window = {window}: chaining needs windows of at least 2 frames")
    ranges = [(0, min(window, num_poses))]
    while ranges[-1][1] < num_poses:
        start = ranges[-1][1] - 1
        ranges.append((start, min(start + window, num_poses)))
    return ranges


def predict_chained(predictor: PredictorLike, frame: npt.NDArray[np.uint8], instruction: str,
                    poses: npt.NDArray[np.float64], grippers: npt.NDArray[np.float64], *,
                    seed: int = 0, steps: int | None = None,
                    first: npt.NDArray[np.uint8] | None = None) -> npt.NDArray[np.uint8]:
    """K plans (K, arms, N, 4, 4), (K, arms, N) from one observation -> (K, N, H, W, 3) uint8.

    ``first``: window 0's prediction (K, T', H, W, 3) when the caller already has it (the same
    call of ``predict_many`` with ``seed``), so that it is not computed twice.
    """
    p = np.asarray(poses)
    g = np.asarray(grippers)
    if p.ndim != 5 or g.ndim != 3 or g.shape != p.shape[:3]:
        raise DreamXError(f"poses/grippers: expected shapes (K, arms, N, 4, 4) and (K, arms, N), "
                          f"got {p.shape} and {g.shape}")
    ranges = chain_windows(p.shape[2], int(predictor.max_frames))
    a, b = ranges[0]
    if first is None:
        first = predictor.predict_many(frame, instruction, p[:, :, a:b], g[:, :, a:b], seed=seed,
                                       steps=steps)
    elif first.shape[:2] != (p.shape[0], b - a):
        raise DreamXError(f"first: expected window 0's {b - a} frames for {p.shape[0]} plans, "
                          f"got shape {first.shape}")
    videos = [[first[k]] for k in range(p.shape[0])]  # per plan: its windows' new frames
    for w, (a, b) in enumerate(ranges[1:], start=1):
        for k, video in enumerate(videos):
            nxt = predictor.predict(video[-1][-1], instruction, p[k, :, a:b], g[k, :, a:b],
                                    seed=seed + w, steps=steps)
            video.append(nxt[1:])
    return np.stack([np.concatenate(v, axis=0) for v in videos])
