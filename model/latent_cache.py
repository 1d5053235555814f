"""The latent cache: every training clip encoded once (VAE latents of frames and depth, text,
latent-aligned actions, object-mask tokens, V-JEPA targets), since the VAE encode is the slowest
part of a step on a CPU.

A cache is a safetensors file named by a fingerprint of what decides its contents (the model
config, the VAE weights, the clips and the source's ``cache_key``, the options, both mask
thresholds among them), so a changed model or dataset builds a new one; while it is built, parts
of ``CACHE_PART_CLIPS`` clips are saved as they are done and a stopped build resumes from them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from model.data import Clip, ClipSource
from model.distributed import DistInfo, barrier
from model.fast_norm import use_fast_rms_norm
from model.jepa import JepaAlignment
from model.losses import project_mask_to_tokens
from model.onednn import use_onednn_conv3d
from model.train_config import TrainConfig
from model.train_errors import DatasetError
from model.vae import frames_to_video

__all__ = ["CACHE_PART_CLIPS", "LatentCache", "build_cache", "load_or_build_cache"]


def _identity_actions(arms: int, t: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(np.eye(4), (arms, t, 1, 1)), np.zeros((arms, t))


@dataclass
class LatentCache:
    """Per-clip tensors the objectives need, stacked along dim 0 (index = position in `clips`)."""

    clips: list[int]
    latents: torch.Tensor
    depth: torch.Tensor
    has_depth: torch.Tensor
    text: torch.Tensor
    A: torch.Tensor
    A_inv: torch.Tensor
    g: torch.Tensor
    mask_tokens: torch.Tensor
    has_mask: torch.Tensor
    jepa_tokens: torch.Tensor | None = None
    jepa_inside: torch.Tensor | None = None

    def tensors(self) -> dict[str, torch.Tensor]:
        out = {k: v for k, v in dataclasses.asdict(self).items()
               if isinstance(v, torch.Tensor)}
        out["clips"] = torch.tensor(self.clips, dtype=torch.int64)
        return out

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> LatentCache:
        kw: dict[str, Any] = dict(t)
        kw["clips"] = [int(i) for i in t["clips"].tolist()]
        kw.setdefault("jepa_tokens", None)
        kw.setdefault("jepa_inside", None)
        return cls(**kw)

    def batch(self, rows: Sequence[int], device: torch.device) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(list(rows), dtype=torch.long)
        out = {k: v[idx].to(device) for k, v in self.tensors().items() if k != "clips"}
        return out


def _fingerprint(parts: Any, source: ClipSource, config: TrainConfig, clips: Sequence[int],
                 jepa: bool) -> str:
    # A source may name what else decides its clips (cameras, plan convention) as `cache_key`.
    extra = [str(source.cache_key)] if hasattr(source, "cache_key") else []
    model = parts.config.to_dict()
    # The gate and the depth are the transformer's, not the latents': a gated or deepened copy of
    # a model (`dreamx-phi model with-gripper-gate`, `... deepen`) reuses its cache. Caches from
    # before the gate option keep their key; those from before the depth was left out do not.
    model["action"].pop("gripper_gate", None)
    model["action"].pop("gripper_tokens", None)
    if not model["action"].get("gripper_offset_m"):  # the paper's poses: older caches' key
        model["action"].pop("gripper_offset_m", None)
    model["transformer"].pop("num_layers", None)
    model.pop("trained_on", None)  # a record for tools; the source's cache_key names the clips
    # The V-JEPA targets' mask threshold decides which teacher tokens are cached as inside the
    # object; named when it is not the default, so caches from before keep their key.
    if jepa and config.jepa.mask_threshold:
        extra.append(f"jepa.mask_threshold={config.jepa.mask_threshold!r}")
    h = hashlib.sha256()
    h.update(json.dumps([model, len(source), list(clips), config.action_agnostic,
                         config.depth_max_m, config.fm.mask_threshold, config.jepa_teacher,
                         jepa, *extra]).encode())
    for v in parts.vae.vae.state_dict().values():
        h.update(v.detach().float().cpu().numpy().tobytes()[:4096])
    return h.hexdigest()[:16]


#: Clips per saved part of a cache being built (an interrupted build resumes from its parts).
CACHE_PART_CLIPS = 200


@torch.no_grad()
def build_cache(parts: Any, source: ClipSource, clips: Sequence[int], config: TrainConfig,
                device: torch.device, *, jepa: JepaAlignment | None = None,
                show: bool = True, parts_dir: Path | None = None,
                part_clips: int = CACHE_PART_CLIPS) -> LatentCache:
    """Encode every clip once: VAE latents of frames and depth, text, actions, mask tokens.

    With ``parts_dir``, every ``part_clips`` clips are saved there (atomically) as they are done,
    and parts already there are loaded instead of encoded: a build that was stopped resumes. The
    folder must belong to this exact cache (``load_or_build_cache`` names it by fingerprint).
    """
    from tqdm import tqdm

    rows: dict[str, list[torch.Tensor]] = {}
    with tqdm(total=len(clips), desc="latent cache", unit="clip", disable=not show,
              leave=False) as bar:
        for first in range(0, len(clips), part_clips):
            ids = list(clips[first:first + part_clips])
            file = (parts_dir / f"part-{first:07d}-{len(ids)}.safetensors"
                    if parts_dir is not None else None)
            if file is not None and file.exists():
                part = load_file(str(file))
            else:
                part = _encode_clips(parts, source, ids, config, device, jepa=jepa, bar=bar)
                if file is not None:
                    _save_atomic(part, file)
            if bar.n < first + len(ids):  # loaded, not encoded
                bar.update(first + len(ids) - bar.n)
            for k, v in part.items():
                rows.setdefault(k, []).append(v)
    return LatentCache(clips=list(clips), **{k: torch.cat(v) for k, v in rows.items()})


def _save_atomic(tensors: dict[str, torch.Tensor], file: Path) -> None:
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.parent / f".{file.name}.tmp-{uuid.uuid4().hex[:8]}"
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, file)


def _encode_clips(parts: Any, source: ClipSource, clips: Sequence[int], config: TrainConfig,
                  device: torch.device, *, jepa: JepaAlignment | None,
                  bar: Any) -> dict[str, torch.Tensor]:
    """The cache's tensors for ``clips``, stacked along dim 0 (see :func:`build_cache`)."""
    from model.actions import latent_actions, missing_arms

    mc = parts.config
    vae, text_encoder = parts.vae.to(device), parts.text_encoder.to(device)
    # The same latents, 2-3x faster on a float32 CPU (the switched kernels fall back elsewhere
    # and wherever autograd is on, so the VAE trains as before).
    use_onednn_conv3d(vae)
    use_fast_rms_norm(vae)
    arms = mc.action.num_arms
    p_t, p_h, p_w = mc.transformer.patch_size
    rows: dict[str, list[torch.Tensor]] = {k: [] for k in (
        "latents", "depth", "has_depth", "text", "A", "A_inv", "g", "mask_tokens", "has_mask",
        "jepa_tokens", "jepa_inside")}
    texts: dict[str, torch.Tensor] = {}
    for i in clips:
        bar.update(1)
        clip: Clip = source[i]
        t = clip.num_frames
        if (t - 1) % vae.temporal_factor:
            raise DatasetError(
                f"clip {i} has {t} frames; expected 1 + k * {vae.temporal_factor} (clips of T + 1 "
                "frames with T a multiple of the VAE's temporal factor)"
            )
        if t > mc.max_frames:
            raise DatasetError(
                f"clip {i} has {t} frames; model {mc.name!r} predicts at most max_frames = "
                f"{mc.max_frames} (train a longer window with TrainConfig.max_frames, --frames)"
            )
        h, w = clip.frames.shape[1:3]
        if (h, w) != (mc.height, mc.width):
            raise DatasetError(
                f"clip {i} frames are {h}x{w}; model {mc.name!r} expects {mc.height}x{mc.width}"
            )
        z = vae.encode(frames_to_video(clip.frames, device=device)[None])[0]  # (C, F, h, w)
        rows["latents"].append(z.cpu())
        if clip.depth is not None:
            d = torch.from_numpy(clip.depth).to(device).float().clamp(0, config.depth_max_m)
            d = (d / config.depth_max_m * 2.0 - 1.0)[None, None]  # (1, 1, T, H, W)
            rows["depth"].append(vae.encode_depth(d)[0].cpu())
            rows["has_depth"].append(torch.tensor(True))
        else:
            rows["depth"].append(torch.zeros_like(z).cpu())
            rows["has_depth"].append(torch.tensor(False))
        if clip.instruction not in texts:
            texts[clip.instruction] = text_encoder.encode([clip.instruction])[0].float().cpu()
        rows["text"].append(texts[clip.instruction])
        if clip.poses is None or clip.grippers is None or config.action_agnostic:
            poses, grippers = _identity_actions(arms, t)
        else:
            poses, grippers = clip.poses, clip.grippers
        if poses.shape[0] != arms:
            raise DatasetError(f"clip {i} has {poses.shape[0]} arms; the model has {arms}")
        # The same rule as inference (ActionInputs.from_plans): identity poses with g = 0 mark
        # a missing arm, which takes no part in the reference frame or in gamma (eq. 1-2).
        seq = latent_actions(poses, grippers, present=missing_arms(poses, grippers),
                             epsilon=mc.action.epsilon, temporal_factor=vae.temporal_factor,
                             gripper_offset_m=mc.action.gripper_offset_m)
        a64 = torch.from_numpy(seq.A)
        rows["A"].append(a64.float())
        rows["A_inv"].append(torch.linalg.inv(a64).float())
        rows["g"].append(torch.from_numpy(seq.g).float())
        f, lh, lw = z.shape[1:]
        grid = (f // p_t, lh // p_h, lw // p_w)
        if clip.mask is not None:
            m = torch.from_numpy(clip.mask).float()[None]
            rows["mask_tokens"].append(project_mask_to_tokens(
                m, grid, temporal_stride=vae.temporal_factor,
                threshold=config.fm.mask_threshold)[0])
            rows["has_mask"].append(torch.tensor(True))
        else:
            rows["mask_tokens"].append(torch.zeros(grid))
            rows["has_mask"].append(torch.tensor(False))
        if jepa is not None:
            video = torch.from_numpy(clip.frames).to(device).float().permute(0, 3, 1, 2)[None] / 255
            mask = torch.from_numpy(clip.mask if clip.mask is not None
                                    else np.zeros(clip.frames.shape[:3], bool)).to(device)[None]
            tokens, inside = jepa.teacher_targets(video, mask)
            rows["jepa_tokens"].append(tokens[0].float().cpu())
            rows["jepa_inside"].append(inside[0].cpu())
    return {k: torch.stack(v) for k, v in rows.items() if v}


def load_or_build_cache(path: Path, parts: Any, source: ClipSource, clips: Sequence[int],
                        config: TrainConfig, info: DistInfo, *, jepa: JepaAlignment | None,
                        show: bool) -> tuple[LatentCache, bool]:
    """The cache at ``path`` if its fingerprint matches, else encode (rank 0), save atomically.

    While it is built, its parts are kept in ``latents-<key>.parts/`` (removed once the whole
    cache is saved), so a run stopped during the encoding resumes it where it stopped.
    """
    key = _fingerprint(parts, source, config, clips, jepa is not None)
    file = path / f"latents-{key}.safetensors"
    if not file.exists():
        if info.main:
            parts_dir = path / f"latents-{key}.parts"
            cache = build_cache(parts, source, clips, config, info.device, jepa=jepa, show=show,
                                parts_dir=parts_dir)
            _save_atomic(cache.tensors(), file)
            shutil.rmtree(parts_dir, ignore_errors=True)
        barrier(info)
        if info.main:
            return cache, False
    return LatentCache.from_tensors(load_file(str(file))), True
