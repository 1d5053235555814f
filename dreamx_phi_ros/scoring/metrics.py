"""Image metrics of the scorer: PSNR, SSIM (Wang et al. 2004) and the distance to a goal image.

Inputs are uint8 RGB frames of one size; values are computed in [0, 1] pixel units.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from dreamx_phi_ros.errors import DreamXError

Frame = npt.NDArray[np.uint8]

_C1 = 0.01**2
_C2 = 0.03**2


class MetricError(DreamXError):
    """Frames that cannot be compared."""


def _check(a: Frame, b: Frame) -> None:
    if a.shape != b.shape or a.ndim != 3 or a.shape[2] != 3:
        raise MetricError(f"cannot compare frames of shapes {a.shape} and {b.shape}; expected two "
                          "(H, W, 3) frames of one size")


def psnr(a: Frame, b: Frame, *, cap_db: float = 100.0) -> float:
    """Peak signal-to-noise ratio in dB (identical frames give ``cap_db``)."""
    _check(a, b)
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)) / 255.0**2
    return cap_db if mse <= 10 ** (-cap_db / 10) else float(-10.0 * np.log10(mse))


def ssim(a: Frame, b: Frame) -> float:
    """Mean SSIM of the luminance (Gaussian window 11x11, sigma 1.5, as in the paper by Wang),
    over the windows that lie inside the frame, as the paper's own code averages it."""
    _check(a, b)
    if min(a.shape[:2]) < 11:
        raise MetricError(f"cannot take the SSIM of frames of shape {a.shape}: expected at least "
                          "11x11 pixels (the window)")
    x = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0
    y = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0

    def blur(image: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return np.asarray(cv2.GaussianBlur(image, (11, 11), 1.5), dtype=np.float64)

    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    numerator = (2 * mx * my + _C1) * (2 * cxy + _C2)
    denominator = (mx * mx + my * my + _C1) * (vx + vy + _C2)
    return float(np.mean((numerator / denominator)[5:-5, 5:-5]))  # windows inside the frame


def goal_distance(frame: Frame, goal: Frame) -> float:
    """Root-mean-square pixel difference in [0, 1] between a frame and the goal (lower = closer)."""
    _check(frame, goal)
    diff = (frame.astype(np.float64) - goal.astype(np.float64)) / 255.0
    return float(np.sqrt(np.mean(diff**2)))
