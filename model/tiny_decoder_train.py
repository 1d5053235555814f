"""Fit a `TinyDecoder` to a checkpoint's VAE decoder: distillation on the same latents.

The data are clips of a dataset (`model.data.ClipSource`). Each clip's 4n + 1 frames are encoded
by the checkpoint's VAE (the posterior mode, as training encodes them); the target is the full
decoder's output for those latents (`target="full"`, TAEHV's distillation) or the clip's own
frames (`"frames"`). Both go into a cache in the run folder (`targets.safetensors`, keyed by the
VAE's fingerprint, the clips and the target), built once. The tiny decoder then minimises the
mean squared error to the target video (in [-1, 1], so the logged figure is a PSNR against the
target: PSNR = 10 log10(4 / MSE)), plus, with ``object_weight`` W > 0, W times the same error
averaged over the manipulated object's pixels alone (the clips' masks, grown by ``object_margin``
pixels, cached with the targets): the few pixels that tell a held cube from a dropped one, as
the autoencoder stage's ``vae_object_weight`` does for the VAE. A fit can start from another
tiny decoder's weights (``init``). Training checkpoints every `checkpoint_every` steps into
`RUN/checkpoints/step-N` (weights, optimizer, step) and resumes from the latest; the batches
depend only on the seed and the step, so a resumed run draws what an unbroken one would.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from model.checkpoint import load_checkpoint
from model.data import ClipSource
from model.errors import CheckpointError, ModelConfigError
from model.fast_norm import use_fast_rms_norm
from model.losses import grow_masks
from model.onednn import use_onednn_conv3d
from model.tiny_decoder import TinyDecoder, TinyDecoderConfig, vae_fingerprint
from model.train_state import atomic_dir, load_optimizer, optimizer_tensors, write_text_atomic
from model.trainer import latest_checkpoint
from model.vae import VideoVAE, frames_to_video, video_to_frames

__all__ = ["TinyDecoderTrainConfig", "build_targets", "fit_tiny_decoder", "psnr_from_mse"]


@dataclass(frozen=True)
class TinyDecoderTrainConfig:
    """Optimisation of the tiny decoder (AdamW; linear warm-up, linear decay to 0 at the end)."""

    steps: int = 3000
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.0
    warmup_steps: int = 50
    decay_steps: int = 1000
    grad_clip: float = 1.0
    checkpoint_every: int = 100
    log_every: int = 25
    seed: int = 0
    channels: tuple[int, int, int] = (32, 24, 16)
    target: str = "full"
    """What the tiny decoder learns to draw from the encoder's latents: "full", the VAE
    decoder's output (distillation, TAEHV's recipe), or "frames", the clips' true frames."""
    object_weight: float = 0.0
    """Weight of the error over the object's pixels (their mean squared error), added to the
    frame's; 0: none."""
    object_margin: int = 2
    """Pixels by which the object masks are grown for that term (the evaluation's margin)."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ModelConfigError(f"TinyDecoderTrainConfig.{name} = {value!r}: expected an "
                                       "int >= 1")
        for name in ("warmup_steps", "decay_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 <= value <= self.steps:
                raise ModelConfigError(f"TinyDecoderTrainConfig.{name} = {value!r}: expected an "
                                       f"int from 0 to steps = {self.steps}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ModelConfigError(f"TinyDecoderTrainConfig.lr = {self.lr!r}: expected > 0")
        if self.target not in ("full", "frames"):
            raise ModelConfigError(f"TinyDecoderTrainConfig.target = {self.target!r}: expected "
                                   "'full' or 'frames'")
        if not (self.object_weight >= 0 and math.isfinite(self.object_weight)):
            raise ModelConfigError(f"TinyDecoderTrainConfig.object_weight = "
                                   f"{self.object_weight!r}: expected a finite number >= 0")
        if not isinstance(self.object_margin, int) or self.object_margin < 0:
            raise ModelConfigError(f"TinyDecoderTrainConfig.object_margin = "
                                   f"{self.object_margin!r}: expected an int >= 0")
        if not self.grad_clip > 0:
            raise ModelConfigError(f"TinyDecoderTrainConfig.grad_clip = {self.grad_clip!r}: "
                                   "expected > 0")


def psnr_from_mse(mse: float) -> float:
    """PSNR in dB of videos in [-1, 1] (peak-to-peak 2)."""
    return 10.0 * math.log10(4.0 / max(mse, 1e-12))


def lr_factor(step: int, config: TinyDecoderTrainConfig) -> float:
    """Learning-rate multiplier at 0-based ``step``."""
    if config.warmup_steps and step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    left = config.steps - step
    if config.decay_steps and left <= config.decay_steps:
        return max(left, 0) / config.decay_steps
    return 1.0


def build_targets(vae: VideoVAE, source: ClipSource, clips: Sequence[int],
                  progress: Callable[[int], None] | None = None, target: str = "full",
                  masks: list[torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Latents (N, z, F, h, w) float16 and the target frames (N, T, H, W, 3) uint8: the full
    decoder's output for those latents (``target="full"``) or the clips' own frames
    (``"frames"``). With a list ``masks``, each clip's object mask (T, H, W) uint8 is appended to
    it (zeros for a clip without one)."""
    latents, frames = [], []
    use_onednn_conv3d(vae)  # the same outputs, faster on a float32 CPU (as the Predictor's)
    use_fast_rms_norm(vae)
    with torch.no_grad():
        for i in clips:
            clip = source[i]
            n = clip.num_frames
            usable = 1 + (n - 1) // vae.temporal_factor * vae.temporal_factor
            video = frames_to_video(clip.frames[:usable])[None]
            z = vae.encode(video)
            latents.append(z[0].to(torch.float16))
            drawn = (video_to_frames(vae.decode(z))[0] if target == "full"
                     else clip.frames[:usable].copy())
            frames.append(torch.from_numpy(drawn))
            if masks is not None:
                mask = (np.zeros(drawn.shape[:3], dtype=np.uint8) if clip.mask is None
                        else np.asarray(clip.mask[:usable], dtype=np.uint8))
                masks.append(torch.from_numpy(mask))
            if progress is not None:
                progress(1)
    shapes = {tuple(z.shape) for z in latents}
    if len(shapes) != 1:
        raise ModelConfigError(f"the clips encode to latents of different shapes {sorted(shapes)}"
                               "; give clips of one length and frame size")
    return torch.stack(latents), torch.stack(frames)


def _fingerprint(vae_sha256: str, source: ClipSource, clips: Sequence[int], target: str,
                 masks: bool) -> dict[str, Any]:
    described = {"vae_sha256": vae_sha256, "clips": len(clips), "target": target,
                 "source": getattr(source, "cache_key", type(source).__name__),
                 "first_last": [int(clips[0]), int(clips[-1])] if clips else []}
    if masks:  # a cache without masks keeps the description it was written with
        described["masks"] = True
    return described


def _load_or_build(run: Path, vae_sha256: str, vae: VideoVAE, source: ClipSource,
                   clips: Sequence[int], progress: Callable[[int], None] | None, target: str,
                   masks: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The run's target cache: latents, target frames and, with ``masks``, object masks (a
    cache with masks also serves a fit without them)."""
    file, meta_file = run / "targets.safetensors", run / "targets.json"
    want = _fingerprint(vae_sha256, source, clips, target, masks)
    described = meta_file.exists() and json.loads(meta_file.read_text(encoding="utf-8"))
    if file.exists() and described in (want, {**want, "masks": True}):
        data = load_file(str(file))
        return data["latents"], data["frames"], data.get("masks") if masks else None
    meta_file.unlink(missing_ok=True)  # no description, no reuse, until the new cache is whole
    mask_list: list[torch.Tensor] | None = [] if masks else None
    latents, frames = build_targets(vae, source, clips, progress, target, mask_list)
    tensors = {"latents": latents.contiguous(), "frames": frames.contiguous()}
    if mask_list is not None:
        tensors["masks"] = torch.stack(mask_list).contiguous()
    tmp = file.with_name(f".{file.name}.tmp")
    save_file(tensors, str(tmp))
    tmp.replace(file)
    write_text_atomic(meta_file, json.dumps(want))
    return latents, frames, tensors.get("masks")


def _batch(n: int, size: int, step: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.randint(0, n, (size,), generator=g)


def fit_tiny_decoder(checkpoint: str | Path, source: ClipSource, run: str | Path,
                     config: TinyDecoderTrainConfig, *, clips: Sequence[int] | None = None,
                     held_out: int = 0, resume: bool = False, init: TinyDecoder | None = None,
                     log: Callable[[str], None] = print,
                     progress: Callable[[int], None] | None = None) -> tuple[TinyDecoder,
                                                                             dict[str, Any]]:
    """Fit a tiny decoder to ``checkpoint``'s VAE; returns it and its figures.

    ``held_out``: the last N clips are not trained on; the figures give the PSNR against the
    targets on them (and on the training clips), for the tiny decoder as trained. ``init``: a
    tiny decoder of the same sizes, fitted to the same VAE, whose weights a fit that resumes
    nothing starts from (a resumed run goes on from its own checkpoint)."""
    checkpoint, run = Path(checkpoint), Path(run)
    if run.exists() and any(run.iterdir()) and not resume:
        raise CheckpointError(f"{run} is not empty: pass resume=True (--resume) to continue it")
    run.mkdir(parents=True, exist_ok=True)
    vae = load_checkpoint(checkpoint, device="cpu", dtype=torch.float32).vae.eval()
    rows = list(range(len(source))) if clips is None else list(clips)
    if len(rows) <= held_out:
        raise ModelConfigError(f"{len(rows)} clips and held_out = {held_out}: nothing to train on")
    vae_sha256 = vae_fingerprint(checkpoint)  # hashes every VAE weight: once per fit
    latents, frames, masks = _load_or_build(run, vae_sha256, vae, source, rows, progress,
                                            config.target, masks=config.object_weight > 0)
    if masks is not None and not bool(masks[:len(rows) - held_out].any()):
        raise ModelConfigError(f"object_weight = {config.object_weight} but no training clip has "
                               "an object mask (record the dataset with masks, or pass 0)")
    n_train = len(rows) - held_out
    z_dim = int(latents.shape[1])
    dconfig = TinyDecoderConfig(z_dim=z_dim, channels=config.channels,
                                temporal_factor=vae.temporal_factor,
                                spatial_factor=vae.config.scale_factor_spatial,
                                vae_sha256=vae_sha256)
    torch.manual_seed(config.seed)
    decoder = TinyDecoder(dconfig)
    if init is not None:
        if init.config != dconfig:
            raise CheckpointError(f"the initial tiny decoder has {init.config.to_dict()}; this fit "
                                  f"needs {dconfig.to_dict()} (the same channels and VAE)")
        decoder.load_state_dict(init.state_dict())
    opt = torch.optim.AdamW(decoder.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start = 0
    last = latest_checkpoint(run) if resume else None
    if last is not None:
        state = json.loads((last / "state.json").read_text(encoding="utf-8"))
        was = {**_ADDED_SINCE, **_fixed(state["config"])}
        now = _fixed(_config_dict(config))
        if was != now:
            changed = sorted(k for k in now if was.get(k) != now[k])
            trained = ", ".join(f"{k} = {was.get(k)}" for k in changed)
            raise CheckpointError(f"{last} was trained with {trained}; resume with the same "
                                  f"options (only the schedule's may change: "
                                  f"{', '.join(_SCHEDULE)})")
        if init is not None:
            log(f"resuming {last}: the initial tiny decoder is not used")
        if int(state["step"]) > config.steps:
            raise CheckpointError(f"{last} is at step {state['step']}, past steps = "
                                  f"{config.steps}")
        decoder.load_state_dict(load_file(str(last / "model.safetensors")))
        load_optimizer(opt, load_file(str(last / "optimizer.safetensors")), state["optimizer"])
        start = int(state["step"])
        log(f"resumed {run} at step {start}")
    decoder.train()
    t0, losses, object_losses = time.perf_counter(), [], []
    for step in range(start, config.steps):
        for group in opt.param_groups:
            group["lr"] = config.lr * lr_factor(step, config)
        idx = _batch(n_train, config.batch_size, step, config.seed)
        pred = decoder(latents[idx].float())
        target = frames[idx].float().div(127.5).sub(1.0).permute(0, 4, 1, 2, 3)
        frame_mse = F.mse_loss(pred, target)
        loss = frame_mse
        if masks is not None:
            object_mse = _object_mse(pred, target, masks[idx], config.object_margin)
            loss = loss + config.object_weight * object_mse
            object_losses.append(float(object_mse.detach()))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(decoder.parameters(), config.grad_clip)
        opt.step()
        losses.append(float(frame_mse.detach()))
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            mse = float(np.mean(losses))
            entry = {"step": done, "mse": mse, "psnr_vs_target": psnr_from_mse(mse),
                     "step_s": (time.perf_counter() - t0) / len(losses)}
            if object_losses:  # the object term's error, logged apart from the frame's
                entry["object_mse"] = float(np.mean(object_losses))
                entry["object_psnr_vs_target"] = psnr_from_mse(entry["object_mse"])
            with (run / "log.jsonl").open("a", encoding="utf-8") as f:
                f.write(json.dumps(entry) + "\n")
            log(f"step {done}: mse {mse:.5f} ({entry['psnr_vs_target']:.2f} dB against "
                f"{_TARGETS[config.target]}"
                + (f"; object {entry['object_psnr_vs_target']:.2f} dB" if object_losses else "")
                + f"), {entry['step_s']:.2f} s/step")
            t0, losses, object_losses = time.perf_counter(), [], []
        if done % config.checkpoint_every == 0 or done == config.steps:
            _save(run, decoder, opt, done, config)
    decoder.eval().requires_grad_(False)
    figures = {"train": _psnr(decoder, latents[:n_train], frames[:n_train]),
               "held_out": _psnr(decoder, latents[n_train:], frames[n_train:]) if held_out
               else None,
               "clips": {"train": n_train, "held_out": held_out}, "steps": config.steps,
               "target": config.target, "against": _TARGETS[config.target],
               "object_weight": config.object_weight, "object_margin": config.object_margin}
    return decoder, figures


_TARGETS = {"full": "the full decoder", "frames": "the true frames"}

_SCHEDULE = ("steps", "warmup_steps", "decay_steps", "checkpoint_every", "log_every")
"""Options a resumed run may change (a longer run, as the trainer's --resume with more --steps)."""


_ADDED_SINCE: dict[str, Any] = {"target": "full", "object_weight": 0.0, "object_margin": 2}
"""Options added after the first fits, with what a checkpoint written before them was fitted
with (before ``target`` existed, every fit drew the full decoder's output; before
``object_weight``, none weighed the object's pixels)."""


def _object_mse(pred: torch.Tensor, target: torch.Tensor, masks: torch.Tensor, margin: int
                ) -> torch.Tensor:
    """Mean squared error of (B, 3, T, H, W) videos over the pixels of (B, T, H, W) object
    masks grown by ``margin``; 0 for a batch without an object pixel."""
    weight = grow_masks(masks, margin)[:, None]  # (B, 1, T, H, W), broadcast over the colour channels
    pixels = weight.sum() * pred.shape[1]
    if not bool(pixels > 0):
        return pred.new_zeros(())
    return ((pred - target).square() * weight).sum() / pixels


def _fixed(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in _SCHEDULE}


def _config_dict(config: TinyDecoderTrainConfig) -> dict[str, Any]:
    d = asdict(config)
    d["channels"] = list(config.channels)
    return d


def _save(run: Path, decoder: TinyDecoder, opt: torch.optim.Optimizer, step: int,
          config: TinyDecoderTrainConfig) -> None:
    name = f"step-{step:07d}"
    with atomic_dir(run / "checkpoints" / name) as tmp:
        save_file({k: v.detach().contiguous() for k, v in decoder.state_dict().items()},
                  str(tmp / "model.safetensors"))
        tensors, meta = optimizer_tensors(opt)
        save_file(tensors, str(tmp / "optimizer.safetensors"))
        (tmp / "state.json").write_text(json.dumps({"step": step, "optimizer": meta,
                                                    "config": _config_dict(config)}),
                                        encoding="utf-8")
    write_text_atomic(run / "checkpoints" / "latest", name)
    for old in sorted((run / "checkpoints").glob("step-*"))[:-2]:  # keep the last two
        for f in old.iterdir():
            f.unlink()
        old.rmdir()


@torch.no_grad()
def _psnr(decoder: TinyDecoder, latents: torch.Tensor, frames: torch.Tensor) -> float:
    """Mean PSNR (dB, uint8 frames) of the tiny decoder's frames against the target frames."""
    values = []
    for i in range(len(latents)):
        got = video_to_frames(decoder(latents[i:i + 1].float()))[0].astype(np.float64)
        mse = float(np.mean((got - frames[i].numpy().astype(np.float64)) ** 2))
        values.append(10.0 * math.log10(255.0**2 / max(mse, 1e-12)))
    return float(np.mean(values))

