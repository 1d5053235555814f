"""The models the evaluation compares: the checkpoint as loaded, its action-blind copy, and its
VAE's drawing of the truth (the autoencoder's bound)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dreamx_phi_ros.evaluation.config import EvalError


def action_blind(predictor: Any) -> Any:
    """A copy of ``predictor`` whose PRoPE branches (and gripper tokens, if any) output zero:
    the plan cannot reach it."""
    import torch

    blind = copy.deepcopy(predictor)
    zeroed = 0
    with torch.no_grad():
        for name, module in blind.transformer.named_modules():
            if name.endswith("action_branch"):
                for layer in (module.to_out, module.gripper):
                    layer.weight.zero_()
                    layer.bias.zero_()
                zeroed += 1
            elif name.endswith("gripper_tokens"):
                module.reset_output()
    if zeroed == 0:
        raise EvalError("the model has no action branch to zero (no '*.action_branch' module)")
    return blind


def with_teacher_sampler(predictor: Any) -> Any:
    """``predictor`` sampling with the teacher's N-step Euler sampler whatever its checkpoint
    records (until the trainer wrote each stage's sampler, a teacher's export recorded the
    preset's, the student's re-noising one). Changes the object it is given."""
    import dataclasses

    config = predictor.config
    predictor.config = dataclasses.replace(
        config, sampler=dataclasses.replace(config.sampler, kind="teacher"))
    return predictor


def vae_reconstruction(predictor: Any, frames: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The true clip through the model's VAE (encode, decode): no prediction can beat its PSNR
    by much, so it tells how much of the error is the autoencoder's. A clip of other than 4n + 1
    frames is padded by holding its last frame, as the model's windows are, and cropped back."""
    import torch

    from model.vae import frames_to_video

    pad = -(len(frames) - 1) % predictor.vae.temporal_factor
    held = np.concatenate([frames, np.repeat(frames[-1:], pad, axis=0)])
    with torch.no_grad():
        x = frames_to_video(held, device=predictor.device, dtype=predictor.dtype)[None]
        return np.asarray(predictor.decode(predictor.vae.encode(x), len(frames))[0])


def autoencoded_ends(predictor: Any, frames: NDArray[np.uint8], horizon: int) -> NDArray[np.uint8]:
    """Frame ``horizon - 1`` of each candidate's true rollout (K, N, H, W, 3) as the model's VAE
    draws it: the window of the model's length that ends there, encoded and decoded, its last
    frame (K, H, W, 3). A predicted window's last frame is decoded the same way, so a plan choice
    on these frames is about the best a prediction through this autoencoder can do: what the
    VAE does not draw (a cube's fate, say), a transformer on its latents can hardly rank."""
    first = max(0, horizon - predictor.max_frames)
    return np.stack([vae_reconstruction(predictor, v[first:horizon])[-1] for v in frames])


def load_model(path: Path, decoder: str = "full") -> Any:
    from model.errors import ModelError
    from model.predictor import Predictor

    try:
        return Predictor.from_checkpoint(path, device="cpu", dtype="float32", decoder=decoder)
    except ModelError as exc:
        raise EvalError(f"{path}: {exc}") from exc
