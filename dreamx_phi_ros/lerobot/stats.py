"""Feature statistics exactly as lerobot's ``compute_stats`` computes them.

v2.1 (lerobot 0.3.3): min, max, mean, std (numpy), count. v3.0 (lerobot 0.4.4): the same keys from
``RunningQuantileStats`` (std from the mean of squares) plus quantiles q01, q10, q50, q90, q99 from
a 5000-bin histogram. Images: frames sampled with ``sample_indices``, downsampled with
``auto_downsample_height_width``, per channel, divided by 255, shape (3, 1, 1); count = frames
sampled. Vectors: over frames, shape (D,); scalars shape (1,). Episodes are aggregated with the
parallel-variance formula; quantiles as count-weighted means (as lerobot does).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Format = Literal["v2.1", "v3.0"]
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
_BINS = 5000
Stats = dict[str, np.ndarray]


def estimate_num_samples(
    dataset_len: int, min_num_samples: int = 100, max_num_samples: int = 10_000, power: float = 0.75
) -> int:
    """lerobot's heuristic for how many frames of an episode feed the image statistics."""
    if dataset_len < min_num_samples:
        min_num_samples = dataset_len
    return max(min_num_samples, min(int(dataset_len**power), max_num_samples))


def sample_indices(data_len: int) -> list[int]:
    """The frame indices lerobot samples for image statistics."""
    num_samples = estimate_num_samples(data_len)
    return [int(i) for i in np.round(np.linspace(0, data_len - 1, num_samples)).astype(int)]


def auto_downsample(img_chw: np.ndarray, target_size: int = 150, max_size_threshold: int = 300) -> np.ndarray:
    """lerobot's ``auto_downsample_height_width`` on a CxHxW image."""
    _, height, width = img_chw.shape
    if max(width, height) < max_size_threshold:
        return img_chw
    factor = int(width / target_size) if width > height else int(height / target_size)
    return img_chw[:, ::factor, ::factor]


def _quantile(hist: np.ndarray, edges: np.ndarray, target: float) -> float:
    cumsum = np.cumsum(hist)
    idx = int(np.searchsorted(cumsum, target))
    if idx == 0:
        return float(edges[0])
    if idx >= len(cumsum):
        return float(edges[-1])
    before = cumsum[idx - 1]
    in_bin = cumsum[idx] - before
    if in_bin == 0:
        return float(edges[idx])
    return float(edges[idx] + (target - before) / in_bin * (edges[idx + 1] - edges[idx]))


def _running_quantile_stats(batch: np.ndarray) -> Stats:
    """One-batch ``RunningQuantileStats.update`` + ``get_statistics`` on (N, D) data."""
    batch = batch.reshape(-1, batch.shape[-1])
    mean = np.mean(batch, axis=0)
    mean_sq = np.mean(batch**2, axis=0)
    vmin, vmax = np.min(batch, axis=0), np.max(batch, axis=0)
    stats: Stats = {
        "min": vmin.copy(),
        "max": vmax.copy(),
        "mean": mean.copy(),
        "std": np.sqrt(np.maximum(0, mean_sq - mean**2)),
        "count": np.array([batch.shape[0]]),
    }
    quantiles: list[list[float]] = [[] for _ in QUANTILES]
    for i in range(batch.shape[1]):
        edges = np.linspace(vmin[i] - 1e-10, vmax[i] + 1e-10, _BINS + 1)
        hist, _ = np.histogram(batch[:, i], bins=edges)
        for j, q in enumerate(QUANTILES):
            quantiles[j].append(_quantile(hist.astype(np.float64), edges, q * batch.shape[0]))
    for key, values in zip(QUANTILE_KEYS, quantiles, strict=True):
        stats[key] = np.array(values)
    return stats


def vector_stats(data: np.ndarray, fmt: Format) -> Stats:
    """Statistics of a numeric column: data (N,) -> shapes (1,), data (N, D) -> shapes (D,)."""
    keepdims = data.ndim == 1
    if fmt == "v2.1":
        return {
            "min": np.min(data, axis=0, keepdims=keepdims),
            "max": np.max(data, axis=0, keepdims=keepdims),
            "mean": np.mean(data, axis=0, keepdims=keepdims),
            "std": np.std(data, axis=0, keepdims=keepdims),
            "count": np.array([len(data)]),
        }
    reshaped = data.reshape(-1, 1) if data.ndim == 1 else data
    if reshaped.shape[0] < 2:
        stats = {
            "min": np.min(reshaped, axis=0),
            "max": np.max(reshaped, axis=0),
            "mean": np.mean(reshaped, axis=0),
            "std": np.std(reshaped, axis=0),
            "count": np.array([data.shape[0]]),
        }
        for key in QUANTILE_KEYS:
            stats[key] = stats["mean"].copy()
    else:
        stats = _running_quantile_stats(reshaped)
        stats["count"] = np.array([data.shape[0]])
    if keepdims:
        stats = {k: v if k == "count" else v.reshape(1) for k, v in stats.items()}
    return stats


def _channel_counts(images_nchw: np.ndarray) -> np.ndarray:
    """(C, 256) pixel-value counts per channel of uint8 images."""
    if images_nchw.dtype != np.uint8:
        raise ValueError(f"image statistics need uint8 frames, got {images_nchw.dtype}")
    channels = images_nchw.shape[1]
    return np.stack(
        [np.bincount(images_nchw[:, c].reshape(-1), minlength=256) for c in range(channels)]
    ).astype(np.float64)


def _stats_from_counts(counts: np.ndarray, fmt: Format) -> Stats:
    """Per-channel statistics of uint8 pixels from their value counts (C, 256): the same numbers
    as lerobot's computation over the pixels themselves, without converting every pixel to
    float. (lerobot 0.4.4 squares the uint8 pixels, which wraps around; the std here is the
    true one.)"""
    values = np.arange(256, dtype=np.float64)
    n = counts.sum(axis=1)
    mean = (counts * values).sum(axis=1) / n
    std = np.sqrt(np.maximum(0.0, (counts * (values[None] - mean[:, None]) ** 2).sum(axis=1) / n))
    present = counts > 0
    vmin = np.array([values[p][0] for p in present])
    vmax = np.array([values[p][-1] for p in present])
    stats: Stats = {"min": vmin, "max": vmax, "mean": mean, "std": std}
    if fmt == "v3.0":
        quantiles: list[list[float]] = [[] for _ in QUANTILES]
        for c in range(counts.shape[0]):
            edges = np.linspace(vmin[c] - 1e-10, vmax[c] + 1e-10, _BINS + 1)
            hist, _ = np.histogram(values[present[c]], bins=edges, weights=counts[c][present[c]])
            for j, q in enumerate(QUANTILES):
                quantiles[j].append(_quantile(hist, edges, q * n[c]))
        for key, qs in zip(QUANTILE_KEYS, quantiles, strict=True):
            stats[key] = np.array(qs)
    return stats


def image_stats(images_nchw: np.ndarray, fmt: Format) -> Stats:
    """Statistics of sampled uint8 frames (N, 3, H, W): per channel in [0, 1], shape (3, 1, 1)."""
    return image_stats_from_counts(_channel_counts(images_nchw), images_nchw.shape[0], fmt)


def image_stats_from_counts(counts: np.ndarray, frames: int, fmt: Format) -> Stats:
    """``image_stats`` from accumulated per-channel value counts (C, 256) of ``frames`` frames."""
    computed = _stats_from_counts(counts, fmt)
    stats = {k: v.reshape(-1, 1, 1) / 255.0 for k, v in computed.items()}
    stats["count"] = np.array([frames])
    return stats


def aggregate(stats_list: list[dict[str, Stats]]) -> dict[str, Stats]:
    """lerobot's ``aggregate_stats``: combine per-episode statistics into dataset statistics."""
    keys = sorted({k for s in stats_list for k in s})
    out: dict[str, Stats] = {}
    for key in keys:
        items = [s[key] for s in stats_list if key in s]
        means = np.stack([s["mean"] for s in items])
        variances = np.stack([s["std"] ** 2 for s in items])
        counts = np.stack([s["count"] for s in items])
        total = counts.sum(axis=0)
        while counts.ndim < means.ndim:
            counts = np.expand_dims(counts, axis=-1)
        mean = (means * counts).sum(axis=0) / total
        variance = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
        agg: Stats = {
            "min": np.min(np.stack([s["min"] for s in items]), axis=0),
            "max": np.max(np.stack([s["max"] for s in items]), axis=0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": total,
        }
        for q in [k for k in items[0] if k.startswith("q") and k[1:].isdigit()]:
            if all(q in s for s in items):
                agg[q] = (np.stack([s[q] for s in items]) * counts).sum(axis=0) / total
        out[key] = agg
    return out


def to_json(stats: dict[str, Stats]) -> dict[str, dict[str, list[float]]]:
    """Nested lists, as lerobot's ``serialize_dict`` writes them."""
    return {k: {s: v.tolist() for s, v in feature.items()} for k, feature in stats.items()}


def from_json(data: dict[str, dict[str, list[float]]]) -> dict[str, Stats]:
    """Inverse of ``to_json``."""
    return {k: {s: np.array(v) for s, v in feature.items()} for k, feature in data.items()}
