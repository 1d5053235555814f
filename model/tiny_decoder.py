"""A tiny video decoder that stands in for the VAE's decoder at inference (TAEHV's idea).

On a CPU the VAE decode is about half of a 4-step rollout (docs/budgets.md): the causal 3D
convolutions of `AutoencoderKLWan` run at every output frame. DESIGN names the remedy: a small
decoder trained to match the full one on the same latents, as TAEHV does for Wan's latents
(LightX2V decodes Wan2.2-TI2V-5B that way). This one follows TAEHV's layout:

- each latent frame is decoded by 2D convolutions; a `MemBlock` mixes a frame's features with
  the previous frame's (the only temporal context, so decoding stays causal);
- two `TGrow`s turn each latent frame into 2, then 4 frames; the causal VAE's latent 0 holds
  frame 0 alone, so the first 3 of the 4F frames are dropped: 4F - 3 = 4(F - 1) + 1 frames;
- three 2x spatial stages (nearest upsampling + a 3x3 convolution, the last a pixel shuffle, as
  Wan2.2's patch-2 output) give the VAE's 8x.

It reads the normalised latents that `VideoVAE.decode` reads and writes the same video layout,
(B, 3, T, H, W) in about [-1, 1]. `model.tiny_decoder_train` fits it; a checkpoint folder keeps it
in `tiny_decoder/` with a SHA-256 of the VAE weights it was fitted to, so a decoder never serves
latents of another VAE.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from model.errors import CheckpointError, ModelConfigError, ModelInputError

__all__ = ["TINY_DECODER_DIR", "TinyDecoder", "TinyDecoderConfig", "load_tiny_decoder",
           "save_tiny_decoder", "vae_fingerprint"]

TINY_DECODER_DIR = "tiny_decoder"
"""Subfolder of a checkpoint that holds its tiny decoder (config.json + model.safetensors)."""


@dataclass(frozen=True)
class TinyDecoderConfig:
    """Sizes of the tiny decoder; the factors are the VAE's (sim-small: 4x time, 8x space)."""

    z_dim: int = 16
    channels: tuple[int, int, int] = (32, 24, 16)
    """Feature channels at 1/8, 1/4 and 1/2 of the frame size."""
    temporal_factor: int = 4
    spatial_factor: int = 8
    vae_sha256: str = ""
    """`vae_fingerprint` of the checkpoint whose VAE decoder this one was fitted to ("" before
    fitting)."""

    def __post_init__(self) -> None:
        if not isinstance(self.z_dim, int) or self.z_dim < 1:
            raise ModelConfigError(f"TinyDecoderConfig.z_dim = {self.z_dim!r}: expected an int >= 1")
        if len(self.channels) != 3 or any(not isinstance(c, int) or c < 1 for c in self.channels):
            raise ModelConfigError(f"TinyDecoderConfig.channels = {self.channels!r}: expected three "
                              "ints >= 1")
        if self.temporal_factor != 4 or self.spatial_factor != 8:
            raise ModelConfigError(
                f"TinyDecoderConfig: temporal_factor = {self.temporal_factor}, spatial_factor = "
                f"{self.spatial_factor}; this decoder is built for a 4x temporal, 8x spatial VAE")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "tiny decoder config") -> TinyDecoderConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ModelConfigError(f"{where}: unknown keys {unknown}; expected some of {sorted(known)}")
        d = dict(data)
        if "channels" in d:
            d["channels"] = tuple(d["channels"])
        return cls(**d)


def _frames_first(fn: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply a 2D module to every frame of x (N, T, C, H, W)."""
    n, t = x.shape[:2]
    y = fn(x.flatten(0, 1))
    return y.view(n, t, *y.shape[1:])


class MemBlock(nn.Module):
    """Residual block over [this frame's features, the previous frame's] (zeros before frame 0)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(2 * channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        past = F.pad(x, (0, 0, 0, 0, 0, 0, 1, 0))[:, :-1]
        h = torch.cat([x, past], dim=2)
        y = _frames_first(self.conv2, F.relu(_frames_first(self.conv1, h)))
        return F.relu(x + y)


class TGrow(nn.Module):
    """Each frame's features -> ``factor`` consecutive frames (a 1x1 convolution, then a split)."""

    def __init__(self, channels: int, factor: int = 2) -> None:
        super().__init__()
        self.factor = factor
        self.conv = nn.Conv2d(channels, channels * factor, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t, c, h, w = x.shape
        y = _frames_first(self.conv, x).view(n, t, self.factor, c, h, w)
        return y.flatten(1, 2)


class TinyDecoder(nn.Module):
    """Normalised latents (B, z, F, h, w) -> video (B, 3, 4(F - 1) + 1, 8h, 8w)."""

    def __init__(self, config: TinyDecoderConfig) -> None:
        super().__init__()
        self.config = config
        c0, c1, c2 = config.channels
        self.conv_in = nn.Conv2d(config.z_dim, c0, 3, padding=1)
        self.mem0 = MemBlock(c0)
        self.grow0 = TGrow(c0)
        self.up1 = nn.Conv2d(c0, c1, 3, padding=1)
        self.mem1 = MemBlock(c1)
        self.grow1 = TGrow(c1)
        self.up2 = nn.Conv2d(c1, c2, 3, padding=1)
        self.mid2 = nn.Conv2d(c2, c2, 3, padding=1)
        self.conv_out = nn.Conv2d(c2, 3 * 4, 3, padding=1)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        if latents.ndim != 5 or latents.shape[1] != self.config.z_dim:
            raise ModelInputError(f"latents of shape {tuple(latents.shape)}: expected (B, "
                                  f"{self.config.z_dim}, F, h, w)")
        x = latents.transpose(1, 2)  # (B, F, z, h, w): frames first
        x = F.relu(_frames_first(self.conv_in, x))
        x = self.grow0(self.mem0(x))
        x = F.relu(_frames_first(self.up1, _upsample(x)))
        x = self.grow1(self.mem1(x))[:, 3:]  # latent 0 is frame 0 alone
        x = F.relu(_frames_first(self.up2, _upsample(x)))
        x = F.relu(_frames_first(self.mid2, x))
        x = _frames_first(nn.PixelShuffle(2), _frames_first(self.conv_out, x))
        return x.transpose(1, 2)


def _upsample(x: torch.Tensor) -> torch.Tensor:
    n, t = x.shape[:2]
    y = F.interpolate(x.flatten(0, 1), scale_factor=2.0, mode="nearest")
    return y.view(n, t, *y.shape[1:])


def vae_fingerprint(checkpoint: str | Path) -> str:
    """SHA-256 over the tensors of a checkpoint folder's vae.safetensors (names, dtypes, shapes
    and values in name order), so a folder saved again with the same weights keeps it."""
    from safetensors import safe_open

    file = Path(checkpoint) / "vae.safetensors"
    if not file.is_file():
        raise CheckpointError(f"{file}: no such file (a checkpoint folder holds its VAE there)")
    digest = hashlib.sha256()
    with safe_open(str(file), framework="pt") as f:
        for key in sorted(f.keys()):
            t = f.get_tensor(key).contiguous()
            digest.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
            digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_tiny_decoder(checkpoint: str | Path, decoder: TinyDecoder) -> Path:
    """Write ``decoder`` into ``checkpoint/tiny_decoder`` (replacing one that is there)."""
    if not decoder.config.vae_sha256:
        raise CheckpointError("this tiny decoder names no VAE (config.vae_sha256 is empty): fit "
                              "it with model.tiny_decoder_train before saving it")
    folder = Path(checkpoint) / TINY_DECODER_DIR
    tmp = folder.with_name(f".{TINY_DECODER_DIR}.tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in decoder.state_dict().items()}
    save_file(state, str(tmp / "model.safetensors"))
    (tmp / "config.json").write_text(json.dumps(decoder.config.to_dict(), indent=2) + "\n",
                                     encoding="utf-8")
    if folder.exists():
        for f in folder.iterdir():
            f.unlink()
        folder.rmdir()
    tmp.rename(folder)
    return folder


def load_tiny_decoder(checkpoint: str | Path) -> TinyDecoder:
    """The tiny decoder of a checkpoint folder, checked against the folder's VAE."""
    folder = Path(checkpoint) / TINY_DECODER_DIR
    if not (folder / "config.json").is_file() or not (folder / "model.safetensors").is_file():
        raise CheckpointError(f"{folder}: no tiny decoder here (config.json + model.safetensors); "
                              "fit one with `dreamx-phi tiny-decoder`")
    try:
        data = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{folder / 'config.json'}: not JSON ({exc})") from exc
    config = TinyDecoderConfig.from_dict(data, where=str(folder / "config.json"))
    vae = vae_fingerprint(checkpoint)
    if config.vae_sha256 != vae:
        raise CheckpointError(
            f"{folder} was fitted to a VAE with SHA-256 {config.vae_sha256[:12]}..., but "
            f"{Path(checkpoint) / 'vae.safetensors'} is {vae[:12]}...: fit it again for this VAE")
    decoder = TinyDecoder(config)
    state = load_file(str(folder / "model.safetensors"))
    expected = decoder.state_dict()
    if set(state) != set(expected) or any(state[k].shape != expected[k].shape for k in state):
        raise CheckpointError(f"{folder / 'model.safetensors'}: tensors do not match the config's "
                              f"sizes {config.channels}")
    decoder.load_state_dict(state)
    return decoder.eval().requires_grad_(False)
