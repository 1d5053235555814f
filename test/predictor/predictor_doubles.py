"""A deterministic stand-in for ``model.Predictor`` (the ``PredictorLike`` seam), for node tests.

Frame k of a rollout is a constant image whose channels encode the call: red = k, green = the
rounded x of the left arm's pose k (in cm, mod 256), blue = the first pixel of the input frame.
Tests can thus check the order of frames, which plan they belong to and which observation was used.
A test that needs the model to stay busy until it has queued more plans passes a ``gate``: every
call waits until the gate is set, so the test, not a sleep, decides when the model is free.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import numpy.typing as npt


class EncodingPredictor:
    """Implements PredictorLike; records every call; optional artificial latency."""

    def __init__(self, *, image_size: tuple[int, int] = (12, 16), max_frames: int = 9,
                 delay_s: float = 0.0, gate: threading.Event | None = None) -> None:
        self._image_size = image_size
        self.gate = gate
        self._max_frames = max_frames
        self.delay_s = delay_s
        self.calls: list[tuple[str, int]] = []  # ("predict" | "predict_many", K)
        self.instructions: list[str] = []
        self._lock = threading.Lock()

    @property
    def image_size(self) -> tuple[int, int]:
        return self._image_size

    @property
    def max_frames(self) -> int:
        return self._max_frames

    @property
    def name(self) -> str:
        return "encoding-double"

    def _rollout(self, frame: npt.NDArray[np.uint8], poses: npt.NDArray[np.float64]
                 ) -> npt.NDArray[np.uint8]:
        horizon = poses.shape[1]
        out = np.empty((horizon, *self._image_size, 3), np.uint8)
        for k in range(horizon):
            out[k, ..., 0] = k
            out[k, ..., 1] = round(float(poses[0, k, 0, 3]) * 100) % 256
            out[k, ..., 2] = frame[0, 0, 0]
        return out

    def _wait(self) -> None:
        if self.gate is not None and not self.gate.wait(timeout=30.0):
            raise TimeoutError("EncodingPredictor: the test never opened the gate")
        time.sleep(self.delay_s)

    def predict(self, frame: npt.NDArray[np.uint8], instruction: str,
                poses: npt.NDArray[np.float64], grippers: npt.NDArray[np.float64], *,
                seed: int = 0, steps: int | None = None) -> npt.NDArray[np.uint8]:
        with self._lock:
            self.calls.append(("predict", 1))
            self.instructions.append(instruction)
        self._wait()
        return self._rollout(frame, poses)

    def predict_many(self, frame: npt.NDArray[np.uint8], instruction: str,
                     poses: npt.NDArray[np.float64], grippers: npt.NDArray[np.float64], *,
                     seed: int = 0, steps: int | None = None) -> npt.NDArray[np.uint8]:
        with self._lock:
            self.calls.append(("predict_many", poses.shape[0]))
            self.instructions.append(instruction)
        self._wait()
        return np.stack([self._rollout(frame, p) for p in poses])
