"""Per-frame image metrics of the evaluation: PSNR, SSIM, the object-region PSNR, and the
resizing of frames and masks to the model's image size."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dreamx_phi_ros.evaluation.config import EvalError

OBJECT_MARGIN = 2
"""Pixels by which the object mask is grown for the object-region PSNR."""


def psnr(pred: NDArray[np.uint8], true: NDArray[np.uint8]) -> NDArray[np.float64]:
    """PSNR in dB per frame of (T, H, W, 3) uint8 videos (peak 255; identical frames give 100)."""
    if pred.shape != true.shape:
        raise EvalError(f"psnr: shapes differ, {pred.shape} vs {true.shape}")
    err = (pred.astype(np.float64) - true.astype(np.float64)) ** 2
    mse = err.reshape(err.shape[0], -1).mean(axis=1)
    with np.errstate(divide="ignore"):
        out = 10.0 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-10))
    return np.minimum(out, 100.0)


def ssim(pred: NDArray[np.uint8], true: NDArray[np.uint8]) -> NDArray[np.float64]:
    """SSIM per frame (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K = 0.01, 0.03),
    computed per channel and averaged over the windows that lie inside the frame, as the
    paper's own code does (no window reaches past the border into padding)."""
    import cv2

    if pred.shape != true.shape:
        raise EvalError(f"ssim: shapes differ, {pred.shape} vs {true.shape}")
    if pred.ndim != 4 or min(pred.shape[1:3]) < 11:
        raise EvalError(f"ssim: frames of shape {pred.shape[1:]}; expected (H, W, 3) frames of "
                        "at least 11x11 pixels (the window)")
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    out = np.empty(pred.shape[0])

    def blur(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(cv2.GaussianBlur(a, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT))

    for k in range(pred.shape[0]):
        x = pred[k].astype(np.float64)
        y = true[k].astype(np.float64)
        mx, my = blur(x), blur(y)
        vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
        out[k] = float(s[5:-5, 5:-5].mean())  # the windows whole inside the frame
    return out


def object_psnr(pred: NDArray[np.uint8], true: NDArray[np.uint8], mask: NDArray[np.bool_],
                margin: int = OBJECT_MARGIN) -> float | None:
    """dB over the object's pixels of (N, H, W, 3) frames: those of the (N, H, W) mask grown by
    ``margin`` pixels (its blurred edges); None when the mask is empty. The object is well under
    1 % of a frame, so the whole-frame PSNR hardly sees whether a prediction keeps it (identical
    pixels give 100, as :func:`psnr`)."""
    import cv2

    if pred.shape != true.shape or mask.shape != true.shape[:3]:
        raise EvalError(f"object_psnr: shapes differ, {pred.shape} vs {true.shape} with a mask "
                        f"of {mask.shape}")
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    grown = np.stack([cv2.dilate(m.astype(np.uint8), kernel) > 0 for m in mask])
    if not grown.any():
        return None
    err = (pred.astype(np.float64) - true.astype(np.float64)) ** 2
    return min(float(10 * np.log10(255.0**2 / max(float(err[grown].mean()), 1e-10))), 100.0)


def fit_mask(mask: NDArray[np.bool_], size: tuple[int, int]) -> NDArray[np.bool_]:
    """The mask at ``size``: every pixel the object covers in part (a small object survives)."""
    import cv2

    h, w = size
    if mask.shape[1:3] == (h, w):
        return mask
    return np.stack([cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0
                     for m in mask])


def fit_frames(frames: NDArray[np.uint8], size: tuple[int, int]) -> NDArray[np.uint8]:
    """(N, H, W, 3) frames at ``size`` = (height, width), area-averaged; as they are if they fit."""
    import cv2

    h, w = size
    if frames.shape[1:3] == (h, w):
        return frames
    return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])


def mean_or_none(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def ratio_interval(numerators: list[float], denominators: list[float], *, level: float = 0.95,
                   draws: int = 10_000, seed: int = 0) -> tuple[float, float] | None:
    """Percentile bootstrap interval of ``sum(numerators) / sum(denominators)`` over sets.

    Each draw resamples the sets with replacement and keeps a set's two figures together: for
    plan choice its model choice's success and its random choice's expected success (the ratio
    to random), for faithfulness its faithful pairs and its pairs. With the few sets an
    evaluation has, the interval says how far the figure could move on other sets of the same
    kinds. Draws whose denominators sum to 0 are left out. None for fewer than two sets, or
    when no draw has a denominator.
    """
    a, b = np.asarray(numerators, dtype=np.float64), np.asarray(denominators, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise EvalError(f"ratio_interval: {a.shape} numerators vs {b.shape} denominators; "
                        "expected one of each per set")
    if not 0.0 < level < 1.0:
        raise EvalError(f"ratio_interval: level {level} is not in (0, 1)")
    if a.size < 2:
        return None
    index = np.random.default_rng(seed).integers(0, a.size, size=(draws, a.size))
    num, den = a[index].sum(axis=1), b[index].sum(axis=1)
    defined = den > 0  # a draw of sets without a single pair has no ratio: it is left out
    if not defined.any():
        return None
    ratios = num[defined] / den[defined]
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(ratios, [tail, 100.0 - tail])
    return float(low), float(high)
