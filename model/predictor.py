"""`Predictor`: the world model behind one call, for the ROS node, the scorer and the benches.

    predictor = Predictor.from_checkpoint("path/to/checkpoint", device="cpu", dtype="float32")
    video = predictor.predict(frame, "pick up the cube", poses, grippers, seed=0)  # (T, H, W, 3)
    videos = predictor.predict_many(frame, instruction, poses_k, grippers_k)  # (K, T, H, W, 3)

Inputs: `frame` (H, W, 3) uint8 RGB, resized (bilinear, antialiased) to `image_size` if it differs;
`poses` (arms, T, 4, 4) world-frame TCP poses and `grippers` (arms, T) openings in [0, 1], arms in
`arm_names` order ([left, right]); pose k is the pose at plan_stamp + k * period and pose 0 is the
current state, so predicted frame k is the camera image at that time and frame 0 reconstructs the
observation. A missing arm is given as identity poses with g = 0. 1 <= T <= `max_frames`; T need not
be of the form 4n + 1 (padded by holding the last pose, decoded, then cropped: see `model.actions`).
Output frames are at `image_size`.

Sampling: `steps=None` runs the checkpoint's default sampler (`config.sampler.kind`): the student's
fixed schedule (t = 1000, 750, 500, 250, shift 5) or the teacher's N Euler steps. An explicit
`steps` keeps the kind and changes the step count (student: t_i = 1000 (1 - i / steps)).
`predict_many` encodes the observation and the instruction once and runs the K plans as one batch
(chunks of `max_batch`); each plan gets the same noise as `predict` with the same seed, so
`predict_many` equals K `predict` calls to within 1 grey level (tested; a batch of another size
rounds differently).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from model.checkpoint import ModelParts, build_model, load_checkpoint, load_diffusers_wan
from model.config import ModelConfig
from model.errors import ModelInputError
from model.fast_norm import use_fast_rms_norm
from model.onednn import use_onednn_conv3d
from model.prope import ActionInputs
from model.sampler import sample_student, sample_teacher
from model.tiny_decoder import TinyDecoder, load_tiny_decoder
from model.transformer import ti2v_timesteps
from model.vae import frames_to_video, video_to_frames

__all__ = ["Predictor", "resolve_dtype"]

_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16,
           "float64": torch.float64}


def resolve_dtype(dtype: str | torch.dtype) -> torch.dtype:
    """'float32' | 'bfloat16' | 'float16' | 'float64' or a torch dtype."""
    if isinstance(dtype, torch.dtype):
        return dtype
    try:
        return _DTYPES[dtype]
    except KeyError:
        raise ModelInputError(f"dtype {dtype!r}: expected one of {sorted(_DTYPES)}") from None


class Predictor:
    """Action-conditioned video prediction from one observation (see the module docstring)."""

    def __init__(self, parts: ModelParts, *, device: str | torch.device = "cpu",
                 dtype: str | torch.dtype = "float32", max_batch: int = 8,
                 text_cache_size: int = 32, threads: int | None = None, onednn: bool = True,
                 fast_norm: bool = True, tiny_decoder: TinyDecoder | None = None):
        """`threads`: if given, `torch.set_num_threads(threads)` (process-wide). On a shared
        2-core CPU one thread was ~15x faster than two for sim-small (see docs/model.md).
        `onednn`: run the 3D convolutions through oneDNN on a float32 CPU model
        (:mod:`model.onednn`; same output, a faster decode), False keeps PyTorch's choice.
        `fast_norm`: compute the VAE's RMS norms with the channel sum of squares written out on
        a float32 CPU model (:mod:`model.fast_norm`; same output, a faster encode and decode),
        False keeps diffusers' `F.normalize`.
        `tiny_decoder`: decode predictions with it instead of the VAE's decoder
        (:mod:`model.tiny_decoder`; `from_checkpoint(..., decoder="tiny")` loads a folder's)."""
        if threads is not None:
            if not isinstance(threads, int) or threads < 1:
                raise ModelInputError(f"threads = {threads!r}: expected a positive integer")
            torch.set_num_threads(threads)
        self.config: ModelConfig = parts.config
        self.device = torch.device(device)
        self.dtype = resolve_dtype(dtype)
        self.transformer = parts.transformer.to(self.device, self.dtype).eval()
        self.transformer.requires_grad_(False)
        self.vae = parts.vae.to(self.device, self.dtype).eval().requires_grad_(False)
        self.text_encoder = parts.text_encoder.to(self.device).eval()
        self.tiny_decoder = (None if tiny_decoder is None else
                             tiny_decoder.to(self.device, self.dtype).eval().requires_grad_(False))
        """Decodes the predictions when set; the VAE's decoder otherwise."""
        self.onednn_convs = 0
        """3D convolutions switched to oneDNN (0: PyTorch chooses)."""
        if onednn and self.device.type == "cpu" and self.dtype == torch.float32:
            self.onednn_convs = (use_onednn_conv3d(self.vae)
                                 + use_onednn_conv3d(self.transformer))
        self.fast_norms = 0
        """RMS norms of the VAE switched to :class:`model.fast_norm.FastWanRMSNorm`."""
        if fast_norm and self.device.type == "cpu" and self.dtype == torch.float32:
            self.fast_norms = use_fast_rms_norm(self.vae)
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ModelInputError(f"max_batch = {max_batch!r}: expected a positive integer")
        self.max_batch = max_batch
        self._text_cache: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._text_cache_size = text_cache_size
        self.network_calls = 0
        """Transformer forward passes so far (for tests and benches)."""

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str | torch.device = "cpu",
                        dtype: str | torch.dtype = "float32", decoder: str = "full",
                        **kwargs: Any) -> Predictor:
        """Load a checkpoint folder (config.json + *.safetensors). ``decoder``: "full" (the
        VAE's) or "tiny" (the folder's ``tiny_decoder/``, an error where it has none)."""
        if decoder not in ("full", "tiny"):
            raise ModelInputError(f"decoder = {decoder!r}: expected 'full' or 'tiny'")
        dt = resolve_dtype(dtype)
        tiny = load_tiny_decoder(path) if decoder == "tiny" else None
        return cls(load_checkpoint(path, device="cpu", dtype=dt), device=device, dtype=dt,
                   tiny_decoder=tiny, **kwargs)

    @classmethod
    def from_diffusers(cls, folder: str | Path, *, base: ModelConfig,
                       device: str | torch.device = "cpu", dtype: str | torch.dtype = "float32",
                       **kwargs: Any) -> Predictor:
        """Load a diffusers-format Wan2.2 folder (branches zero-initialised)."""
        dt = resolve_dtype(dtype)
        return cls(load_diffusers_wan(folder, base=base, dtype=dt), device=device, dtype=dt,
                   **kwargs)

    @classmethod
    def from_config(cls, config: ModelConfig, *, seed: int = 0, **kwargs: Any) -> Predictor:
        """Random weights (tests, benches)."""
        return cls(build_model(config, seed=seed), **kwargs)

    # -- properties -----------------------------------------------------------------------------
    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the frames the model predicts."""
        return self.config.height, self.config.width

    @property
    def max_frames(self) -> int:
        """Longest horizon T."""
        return self.config.max_frames

    @property
    def arm_names(self) -> tuple[str, ...]:
        """Arm order of poses and grippers."""
        return self.config.arm_names

    @property
    def name(self) -> str:
        """Model name (the preset it was built from)."""
        return self.config.name

    # -- validation -----------------------------------------------------------------------------
    def _check_frame(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        if not isinstance(frame, np.ndarray):
            raise ModelInputError(f"frame: expected a numpy array, got {type(frame).__name__}")
        if frame.dtype != np.uint8:
            raise ModelInputError(f"frame: expected dtype uint8, got {frame.dtype}")
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] < 1 or frame.shape[1] < 1:
            raise ModelInputError(f"frame: expected shape (H, W, 3) RGB, got {frame.shape}")
        return frame

    def _check_plans(self, poses: NDArray[np.floating], grippers: NDArray[np.floating]
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        # poses (K, arms, T, 4, 4), grippers (K, arms, T)
        arms = len(self.arm_names)
        p = np.asarray(poses)
        g = np.asarray(grippers)
        if not np.issubdtype(p.dtype, np.floating) or not np.issubdtype(g.dtype, np.floating):
            raise ModelInputError(f"poses and grippers: expected float arrays, got {p.dtype} and "
                                  f"{g.dtype}")
        if p.ndim != 5 or p.shape[1] != arms or p.shape[3:] != (4, 4) or p.shape[0] < 1:
            raise ModelInputError(f"poses: expected shape (K, {arms}, T, 4, 4) with K >= 1 plans "
                                  f"(arms {list(self.arm_names)}), got {p.shape}")
        if g.shape != p.shape[:3]:
            raise ModelInputError(f"grippers: expected shape {p.shape[:3]} to match the poses, "
                                  f"got {g.shape}")
        T = p.shape[2]
        if not 1 <= T <= self.max_frames:
            raise ModelInputError(f"horizon T = {T}: expected 1 <= T <= max_frames = "
                                  f"{self.max_frames}")
        p = p.astype(np.float64)
        g = g.astype(np.float64)
        if not np.all(np.isfinite(p)) or not np.all(np.isfinite(g)):
            raise ModelInputError("poses and grippers must be finite (found NaN or inf)")
        if np.abs(p[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
            raise ModelInputError("poses: the bottom row of every pose must be [0, 0, 0, 1]")
        r = p[..., :3, :3]
        ortho = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max()
        if ortho > 1e-3 or np.min(np.linalg.det(r)) <= 0:
            raise ModelInputError(f"poses: rotations must be orthonormal with det +1 (largest "
                                  f"deviation {ortho:.3g}); pass rigid TCP poses")
        if g.min() < -1e-6 or g.max() > 1 + 1e-6:
            raise ModelInputError(f"grippers: expected openings in [0, 1], got values in "
                                  f"[{g.min():.3g}, {g.max():.3g}]")
        return p, np.clip(g, 0.0, 1.0)

    @staticmethod
    def _check_seed(seed: object) -> int:
        # torch.Generator.manual_seed takes a Python int in [-2^63, 2^64) and nothing else
        # (not a numpy integer, a float or a bool).
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not (
                -(2**63) <= int(seed) < 2**64):
            raise ModelInputError(f"seed = {seed!r}: expected an integer in [-2^63, 2^64)")
        return int(seed)

    # -- conditioning ---------------------------------------------------------------------------
    @torch.no_grad()
    def encode_observation(self, frame: NDArray[np.uint8]) -> torch.Tensor:
        """(H, W, 3) uint8 -> the observation latent (1, z, 1, h, w)."""
        x = frames_to_video(self._check_frame(frame)[None], device=self.device, dtype=self.dtype)
        x = x.unsqueeze(0)  # (1, 3, 1, H, W)
        if tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x[:, :, 0], size=self.image_size, mode="bilinear",
                              antialias=True, align_corners=False).clamp(-1, 1).unsqueeze(2)
        return self.vae.encode(x)

    @torch.no_grad()
    def encode_text(self, instruction: str) -> torch.Tensor:
        """Instruction -> token states (1, max_tokens, dim), cached (LRU)."""
        if not isinstance(instruction, str):
            raise ModelInputError(f"instruction: expected str, got {type(instruction).__name__}")
        hit = self._text_cache.get(instruction)
        if hit is None:
            hit = self.text_encoder.encode([instruction]).to(self.device, self.dtype)
            self._text_cache[instruction] = hit
            if len(self._text_cache) > self._text_cache_size:
                self._text_cache.popitem(last=False)
        else:
            self._text_cache.move_to_end(instruction)
        return hit

    def actions_for(self, poses: NDArray[np.float64], grippers: NDArray[np.float64]
                    ) -> ActionInputs:
        """Latent-aligned ActionInputs for plans (K, arms, T, 4, 4), (K, arms, T)."""
        return ActionInputs.from_plans(poses, grippers, epsilon=self.config.action.epsilon,
                                       gripper_offset_m=self.config.action.gripper_offset_m,
                                       temporal_factor=self.config.vae.scale_factor_temporal,
                                       device=self.device, dtype=self.dtype)

    # -- rollout --------------------------------------------------------------------------------
    def _denoiser(self, text: torch.Tensor, actions: ActionInputs, frames: int
                  ) -> Any:
        tokens = self.config.tokens_per_frame()

        guidance = self.config.sampler.action_guidance

        def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            self.network_calls += 1
            ts = ti2v_timesteps(t, frames, tokens).to(self.device)
            cond = text.expand(x.shape[0], -1, -1)
            out = self.transformer(x, ts, cond, actions).sample
            if guidance == 1.0:
                return out
            self.network_calls += 1
            blind = self.transformer(x, ts, cond, None).sample  # the plan unseen
            return blind + guidance * (out - blind)

        return denoise

    @torch.no_grad()
    def rollout_latents(self, first_latent: torch.Tensor, text: torch.Tensor,
                        actions: ActionInputs, *, seed: int = 0, steps: int | None = None
                        ) -> torch.Tensor:
        """Clean latents (K, z, F, h, w) for K plans sharing one observation latent."""
        sc = self.config.sampler
        k, frames = actions.A.shape[0], actions.num_frames
        h, w = self.config.latent_size
        shape = (k, self.config.vae.z_dim, frames, h, w)
        gen = torch.Generator().manual_seed(self._check_seed(seed))
        denoise = self._denoiser(text, actions, frames)
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int)
                                  or steps < 1):
            raise ModelInputError(f"steps = {steps!r}: expected a positive integer or None")
        if sc.kind == "student":
            timesteps: tuple[int, ...] = sc.student_timesteps
            if steps is not None and steps != len(timesteps):
                n = sc.num_train_timesteps
                timesteps = tuple(round(n * (1 - i / steps)) for i in range(steps))
            return sample_student(denoise, first_latent, shape, timesteps=timesteps,
                                  shift=sc.student_shift, generator=gen,
                                  num_train_timesteps=sc.num_train_timesteps)
        return sample_teacher(denoise, first_latent, shape, steps=steps or sc.teacher_steps,
                              shift=sc.teacher_shift, generator=gen,
                              num_train_timesteps=sc.num_train_timesteps)

    @torch.no_grad()
    def decode(self, latents: torch.Tensor, num_frames: int) -> NDArray[np.uint8]:
        """Latents (K, z, F, h, w) -> uint8 (K, T, H, W, 3), cropped to num_frames."""
        decode = self.vae.decode if self.tiny_decoder is None else self.tiny_decoder
        video = decode(latents)[:, :, :num_frames]
        return video_to_frames(video)

    @torch.no_grad()
    def predict_many(self, frame: NDArray[np.uint8], instruction: str,
                     poses: NDArray[np.floating], grippers: NDArray[np.floating], *,
                     seed: int = 0, steps: int | None = None) -> NDArray[np.uint8]:
        """K candidate plans from one observation -> (K, T, H, W, 3) uint8."""
        p, g = self._check_plans(poses, grippers)
        seed = self._check_seed(seed)
        first = self.encode_observation(frame)
        text = self.encode_text(instruction)
        T = p.shape[2]
        out = []
        for start in range(0, p.shape[0], self.max_batch):
            sl = slice(start, start + self.max_batch)
            actions = self.actions_for(p[sl], g[sl])
            latents = self.rollout_latents(first, text, actions, seed=seed, steps=steps)
            out.append(self.decode(latents, T))
        return np.concatenate(out, axis=0)

    def predict(self, frame: NDArray[np.uint8], instruction: str, poses: NDArray[np.floating],
                grippers: NDArray[np.floating], *, seed: int = 0, steps: int | None = None
                ) -> NDArray[np.uint8]:
        """One plan (arms, T, 4, 4), (arms, T) -> (T, H, W, 3) uint8."""
        p = np.asarray(poses)
        g = np.asarray(grippers)
        if p.ndim != 4 or g.ndim != 2:
            raise ModelInputError(f"poses/grippers: expected shapes (arms, T, 4, 4) and (arms, T), "
                                  f"got {p.shape} and {g.shape} (use predict_many for K plans)")
        return self.predict_many(frame, instruction, p[None], g[None], seed=seed, steps=steps)[0]
