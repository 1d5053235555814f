"""Chained rollouts past the model's window: the window ranges and how frames carry over."""

from __future__ import annotations

import numpy as np
import pytest

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.predictor.chain import chain_windows, predict_chained


def test_windows_share_one_pose_and_cover_the_plan() -> None:
    assert chain_windows(17, 17) == [(0, 17)]
    assert chain_windows(5, 17) == [(0, 5)]
    assert chain_windows(33, 17) == [(0, 17), (16, 33)]
    assert chain_windows(66, 17) == [(0, 17), (16, 33), (32, 49), (48, 65), (64, 66)]
    assert chain_windows(1, 1) == [(0, 1)]  # one frame fits a one-frame window: no chaining
    with pytest.raises(DreamXError, match="at least 2 frames"):
        chain_windows(10, 1)
    with pytest.raises(DreamXError, match="num_poses = 0"):
        chain_windows(0, 17)


class _Drift:
    """A model whose frame j is its observation brightened by x_j - x_0 of the first arm's plan,
    so a chained video is right only if each window starts from the last frame before it."""

    max_frames = 4
    image_size = (2, 2)
    name = "drift"

    def __init__(self) -> None:
        self.seeds: list[int] = []

    def predict(self, frame: np.ndarray, instruction: str, poses: np.ndarray,
                grippers: np.ndarray, *, seed: int = 0, steps: int | None = None) -> np.ndarray:
        return self.predict_many(frame, instruction, poses[None], grippers[None], seed=seed)[0]

    def predict_many(self, frame: np.ndarray, instruction: str, poses: np.ndarray,
                     grippers: np.ndarray, *, seed: int = 0, steps: int | None = None
                     ) -> np.ndarray:
        if poses.shape[2] > self.max_frames:
            raise AssertionError("a window longer than max_frames reached the model")
        self.seeds.append(seed)
        x = poses[:, 0, :, 0, 3]  # (K, T)
        step = (x - x[:, :1])[:, :, None, None, None]
        return (frame[None, None].astype(np.float64) + step).astype(np.uint8)


def test_each_window_continues_from_the_previous_prediction() -> None:
    K, N = 2, 10
    poses = np.broadcast_to(np.eye(4), (K, 2, N, 4, 4)).copy()
    poses[0, 0, :, 0, 3] = np.arange(N)  # +1 grey level per frame
    poses[1, 0, :, 0, 3] = 2 * np.arange(N)
    model = _Drift()
    frame = np.full((2, 2, 3), 10, np.uint8)
    out = predict_chained(model, frame, "x", poses, np.zeros((K, 2, N)), seed=5)
    assert out.shape == (K, N, 2, 2, 3)
    np.testing.assert_array_equal(out[0, :, 0, 0, 0], 10 + np.arange(N))
    np.testing.assert_array_equal(out[1, :, 0, 0, 0], 10 + 2 * np.arange(N))
    assert model.seeds == [5, 6, 6, 7, 7]  # window 0 batched, then one call per plan and window


def test_a_given_first_window_is_used_and_checked() -> None:
    K, N = 1, 6
    poses = np.broadcast_to(np.eye(4), (K, 2, N, 4, 4)).copy()
    poses[0, 0, :, 0, 3] = np.arange(N)
    model = _Drift()
    frame = np.zeros((2, 2, 3), np.uint8)
    first = np.full((K, 4, 2, 2, 3), 100, np.uint8)
    out = predict_chained(model, frame, "x", poses, np.zeros((K, 2, N)), first=first)
    np.testing.assert_array_equal(out[0, :, 0, 0, 0], [100, 100, 100, 100, 101, 102])
    assert model.seeds == [1]  # window 0 was not run again
    with pytest.raises(DreamXError, match="window 0's 4 frames"):
        predict_chained(model, frame, "x", poses, np.zeros((K, 2, N)), first=first[:, :3])
