"""Frame quality on held-out clips: PSNR and SSIM per predicted frame for every method."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dreamx_phi_ros.evaluation.config import METHODS, EvalConfig, EvalError
from dreamx_phi_ros.evaluation.metrics import fit_frames, fit_mask, mean_or_none, object_psnr, psnr, ssim
from dreamx_phi_ros.evaluation.models import vae_reconstruction


@dataclass(frozen=True, slots=True)
class HeldOutClip:
    frames: NDArray[np.uint8]
    """(T + 1, H, W, 3) true frames."""
    poses: NDArray[np.float64]
    grippers: NDArray[np.float64]
    instruction: str
    episode: int
    start: int
    mask: NDArray[np.bool_] | None = None
    """(T + 1, H, W) manipulated-object mask, where the dataset has one."""


def held_out_clips(dataset: Path, config: EvalConfig, frames: int) -> list[HeldOutClip]:
    """``config.clips`` clips of ``frames`` frames, spread evenly over the dataset."""
    from dreamx_phi_ros.lerobot.reader import ClipConfig, ClipReader

    key = f"observation.images.{config.camera}"
    mask_key = f"observation.mask.{config.camera}"
    probe: Any = ClipReader(dataset, ClipConfig(frames=frames - 1, video_keys=()))
    videos = sorted(k for k, f in probe.info["features"].items() if f["dtype"] == "video")
    if key not in videos:
        raise EvalError(f"{dataset}: no video {key}; the dataset has {videos}")
    keys = (key, mask_key) if mask_key in videos else (key,)
    reader: Any = ClipReader(dataset, ClipConfig(frames=frames - 1, video_keys=keys,
                                                 plan_poses=config.plan_poses))
    starts = reader.clip_starts()
    rows = [i for i, (_, s) in enumerate(starts) if s % config.clip_every == 0]
    if not rows:
        raise EvalError(f"{dataset}: no clip of {frames} frames")
    pick = [rows[round(j)] for j in np.linspace(0, len(rows) - 1, min(config.clips, len(rows)))]
    out = []
    for i in dict.fromkeys(pick):
        raw = reader[i]
        e, s = starts[i]
        mask = np.asarray(raw[mask_key]).astype(bool) if mask_key in raw else None
        out.append(HeldOutClip(frames=np.asarray(raw[key]), poses=np.asarray(raw["plan.poses"]),
                               grippers=np.asarray(raw["plan.grippers"]),
                               instruction=str(raw["task"]), episode=int(e), start=int(s),
                               mask=mask if mask is not None and mask.ndim == 3 else None))
    return out


def frame_quality(student: Any, teacher: Any | None, blind: Any, clips: list[HeldOutClip],
                  config: EvalConfig, show_progress: bool = True
                  ) -> tuple[dict[str, Any], dict[str, NDArray[np.uint8]]]:
    """Per-frame PSNR/SSIM of every method on every clip, and the first clip's videos."""
    from tqdm import tqdm

    size = student.image_size
    per: dict[str, dict[str, list[list[float]]]] = {
        m: {"psnr": [], "ssim": []} for m in METHODS if m != "teacher" or teacher is not None}
    objects: dict[str, list[float]] = {m: [] for m in per}
    seconds: dict[str, float] = {m: 0.0 for m in per}
    sheet: dict[str, NDArray[np.uint8]] = {}
    for n, clip in enumerate(tqdm(clips, desc="eval clips", unit="clip", disable=not show_progress)):
        true = fit_frames(clip.frames, size)
        videos: dict[str, NDArray[np.uint8]] = {}
        for method in per:
            t0 = time.perf_counter()
            if method == "copy":
                videos[method] = np.repeat(true[:1], len(true), axis=0)
            elif method == "vae":
                videos[method] = vae_reconstruction(student, true)
            else:
                model = {"student": student, "teacher": teacher, "blind": blind}[method]
                steps = config.teacher_steps if method == "teacher" else None
                videos[method] = model.predict(true[0], clip.instruction, clip.poses,
                                               clip.grippers, seed=config.seed, steps=steps)
            seconds[method] += time.perf_counter() - t0
            per[method]["psnr"].append(psnr(videos[method], true).tolist())
            per[method]["ssim"].append(ssim(videos[method], true).tolist())
            if clip.mask is not None:
                mask = fit_mask(clip.mask, size)
                value = object_psnr(videos[method][1:], true[1:], mask[1:])
                if value is not None:
                    objects[method].append(value)
        if n == 0:
            sheet = {"true": true, **videos}
    result: dict[str, Any] = {}
    for method, metrics in per.items():
        p = np.array(metrics["psnr"])
        s = np.array(metrics["ssim"])
        result[method] = {
            "psnr_per_frame": p.mean(axis=0).tolist(), "ssim_per_frame": s.mean(axis=0).tolist(),
            "psnr_future_mean": float(p[:, 1:].mean()), "ssim_future_mean": float(s[:, 1:].mean()),
            "psnr_per_clip": p[:, 1:].mean(axis=1).tolist(),
            "object_psnr_future_mean": mean_or_none(objects[method]),
            "clips_with_object_mask": len(objects[method]),
            "seconds_per_clip": seconds[method] / len(clips),
        }
    result["clips"] = [{"episode": c.episode, "start": c.start, "instruction": c.instruction}
                       for c in clips]
    return result, sheet
