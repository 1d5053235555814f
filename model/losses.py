"""Training objectives of the teacher: flow matching with TI2V conditioning, eq. 7, depth MSE.

Conventions (those of diffusers' Wan): latents are ``(B, C, F, H, W)``; the transformer patchifies
them with ``patch = (p_t, p_h, p_w)`` into a token grid ``(F / p_t, H / p_h, W / p_w)``. Latent
frame 0 is the VAE encoding of the observed frame x0 (the causal Wan VAE encodes frame 0 alone and
each later group of ``temporal_stride`` frames into one latent frame).

Flow matching (rectified flow, as Wan trains it): with noise level ``sigma`` in [0, 1],
``x_sigma = (1 - sigma) x0 + sigma * eps`` and the network regresses the velocity
``v = eps - x0``. The transformer's timestep is ``1000 * sigma``. TI2V conditioning keeps the
first latent frame clean, so its tokens get timestep 0 (per-token timesteps) and are excluded
from the loss. Sigma is drawn uniformly and then moved towards the noisy end by the Wan shift
``sigma' = s * sigma / (1 + (s - 1) * sigma)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from model.train_errors import TrainingConfigError, TrainingInputError

__all__ = [
    "FlowMatchingConfig",
    "add_noise",
    "depth_latent_loss",
    "flow_matching_loss",
    "flow_target",
    "object_token_weights",
    "paired_difference_loss",
    "per_token_error",
    "project_mask_to_tokens",
    "sample_sigmas",
    "shift_sigma",
    "token_timesteps",
]


@dataclass(frozen=True, kw_only=True, slots=True)
class FlowMatchingConfig:
    """Hyper-parameters of the teacher's RGB and depth objectives (seed, sections 3.1, 3.3, 3.4)."""

    shift: float = 5.0
    """Wan timestep shift s (5.0 for Wan2.2-TI2V-5B); 1.0 leaves the uniform draw unchanged."""
    num_train_timesteps: int = 1000
    """The transformer sees ``timestep = num_train_timesteps * sigma``."""
    sigma_low: float = 0.0
    """Lower end of the uniform draw of sigma, before the shift."""
    sigma_high: float = 1.0
    """Upper end of the uniform draw of sigma, before the shift."""
    lambda_mask: float = 3.0
    """lambda_m of eq. 7: object-to-background weight ratio before normalisation (>= 1)."""
    mask_threshold: float = 0.0
    """A token is object (m_i = 1) when the mask covers more than this fraction of its pixels."""
    depth_weight: float = 0.1
    """Weight of the depth latent MSE (section 3.3); 0 turns the depth objective off."""
    pair_weight: float = 0.0
    """Weight of the paired-plan term (:func:`paired_difference_loss`; not in the paper) on the
    batch's pairs of clips that open on the same start; 0 turns it off."""

    def __post_init__(self) -> None:
        if not self.shift > 0:
            raise TrainingConfigError(f"FlowMatchingConfig.shift = {self.shift}; expected > 0")
        if self.num_train_timesteps < 1:
            raise TrainingConfigError(
                "FlowMatchingConfig.num_train_timesteps = "
                f"{self.num_train_timesteps}; expected >= 1"
            )
        if not 0.0 <= self.sigma_low < self.sigma_high <= 1.0:
            raise TrainingConfigError(
                f"FlowMatchingConfig.sigma_low/sigma_high = {self.sigma_low}/{self.sigma_high}; "
                "expected 0 <= sigma_low < sigma_high <= 1"
            )
        if not self.lambda_mask >= 1.0:
            raise TrainingConfigError(
                f"FlowMatchingConfig.lambda_mask = {self.lambda_mask}; expected >= 1 (eq. 7)"
            )
        if not 0.0 <= self.mask_threshold < 1.0:
            raise TrainingConfigError(
                f"FlowMatchingConfig.mask_threshold = {self.mask_threshold}; expected in [0, 1)"
            )
        if not self.depth_weight >= 0.0:
            raise TrainingConfigError(
                f"FlowMatchingConfig.depth_weight = {self.depth_weight}; expected >= 0"
            )
        if not self.pair_weight >= 0.0:
            raise TrainingConfigError(
                f"FlowMatchingConfig.pair_weight = {self.pair_weight}; expected >= 0"
            )


# 1. Noise levels and the forward process ---------------------------------------------------------


def shift_sigma(sigma: torch.Tensor, shift: float) -> torch.Tensor:
    """The Wan / SD3 timestep shift ``s * sigma / (1 + (s - 1) * sigma)`` (monotone, fixes 0, 1)."""
    return shift * sigma / (1.0 + (shift - 1.0) * sigma)


def sample_sigmas(
    batch: int, config: FlowMatchingConfig, *, generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """One shifted noise level per sample, ``(B,)`` float32, on ``device``.

    Drawn on the generator's device and then moved (PyTorch refuses a CPU generator for a CUDA
    draw), so a seeded CPU generator gives the same levels whatever ``device`` is.
    """
    where = generator.device if generator is not None else device
    u = torch.rand(batch, generator=generator, device=where).to(device)
    u = config.sigma_low + (config.sigma_high - config.sigma_low) * u
    return shift_sigma(u, config.shift)


def _broadcast_sigma(sigma: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    if sigma.ndim != 1 or sigma.shape[0] != x.shape[0]:
        raise TrainingInputError(
            f"sigma has shape {tuple(sigma.shape)}; expected ({x.shape[0]},), one per sample"
        )
    return sigma.to(x.dtype).view(-1, *([1] * (x.ndim - 1)))


def add_noise(
    x0: torch.Tensor, noise: torch.Tensor, sigma: torch.Tensor, *, first_frame_clean: bool = True
) -> torch.Tensor:
    """``x_sigma = (1 - sigma) x0 + sigma eps`` on ``(B, C, F, H, W)``; frame 0 kept clean."""
    if x0.shape != noise.shape or x0.ndim != 5:
        raise TrainingInputError(
            f"latents {tuple(x0.shape)} and noise {tuple(noise.shape)}: "
            "expected equal (B, C, F, H, W)"
        )
    s = _broadcast_sigma(sigma, x0)
    noisy = (1.0 - s) * x0 + s * noise
    if first_frame_clean:
        noisy = torch.cat([x0[:, :, :1], noisy[:, :, 1:]], dim=2)
    return noisy


def flow_target(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """The rectified-flow velocity target ``eps - x0``."""
    return noise - x0


def token_timesteps(
    sigma: torch.Tensor, grid: tuple[int, int, int], *, num_train_timesteps: int = 1000,
    first_frame_clean: bool = True,
) -> torch.Tensor:
    """Per-token timesteps ``(B, F_tok * H_tok * W_tok)`` in the transformer's token order.

    Tokens of latent frame 0 get 0 under TI2V conditioning (as diffusers' Wan 2.2 TI2V pipeline
    builds them with ``expand_timesteps``); the others ``num_train_timesteps * sigma_b``.
    """
    f, h, w = grid
    t = (sigma.float() * num_train_timesteps).view(-1, 1, 1, 1).expand(-1, f, h, w).clone()
    if first_frame_clean:
        t[:, 0] = 0.0
    return t.reshape(t.shape[0], f * h * w)


# 2. Object-aware weighting (eq. 7) ----------------------------------------------------------------


def latent_frame_count(num_frames: int, temporal_stride: int) -> int:
    """Latent frames of the causal Wan VAE for ``num_frames = 1 + k * stride`` pixel frames."""
    if num_frames < 1 or (num_frames - 1) % temporal_stride:
        raise TrainingInputError(
            f"{num_frames} frames: expected 1 + k * {temporal_stride} (the VAE's temporal stride)"
        )
    return 1 + (num_frames - 1) // temporal_stride


def grow_masks(masks: torch.Tensor, margin: int) -> torch.Tensor:
    """(..., H, W) 0/1 masks grown by ``margin`` pixels (a square dilation), as floats."""
    grown = masks.float()
    if not margin:
        return grown
    flat = grown.reshape(-1, 1, *grown.shape[-2:])
    flat = F.max_pool2d(flat, 2 * margin + 1, stride=1, padding=margin)
    return flat.reshape(grown.shape)


def project_mask_to_tokens(
    mask: torch.Tensor, token_grid: tuple[int, int, int], *, temporal_stride: int = 4,
    threshold: float = 0.0,
) -> torch.Tensor:
    """Project a pixel mask video ``(B, T + 1, H, W)`` onto the token grid: ``(B, F, Hq, Wq)``.

    A token covers latent frame n (pixel frame 0 for n = 0, frames ``4n-3 .. 4n`` otherwise) and
    an ``H / Hq x W / Wq`` pixel block; it is object (m_i = 1) when the mask covers more than
    ``threshold`` of those pixels (``threshold = 0``: any pixel).
    """
    if mask.ndim != 4:
        raise TrainingInputError(f"mask has shape {tuple(mask.shape)}; expected (B, T + 1, H, W)")
    f, hq, wq = token_grid
    b, t, h, w = mask.shape
    if latent_frame_count(t, temporal_stride) != f:
        raise TrainingInputError(
            f"mask has {t} frames -> {latent_frame_count(t, temporal_stride)} latent frames; "
            f"the token grid has {f}"
        )
    if h % hq or w % wq:
        raise TrainingInputError(
            f"mask size {h}x{w} is not a multiple of the token grid {hq}x{wq}"
        )
    m = mask.float()
    # (B, T+1, H, W) -> per latent frame the mean over its pixel frames: (B, F, H, W)
    first = m[:, :1]
    rest = m[:, 1:].reshape(b, f - 1, temporal_stride, h, w).mean(dim=2)
    per_latent = torch.cat([first, rest], dim=1)
    coverage = F.avg_pool2d(per_latent, kernel_size=(h // hq, w // wq))  # (B, F, Hq, Wq)
    return (coverage > threshold).float()


def object_token_weights(
    mask_tokens: torch.Tensor | None, valid: torch.Tensor, *, lambda_mask: float,
    has_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. 7 weights ``w_i``: ``1 + (lambda_m - 1) m_i`` normalised to mean 1 over valid tokens.

    ``valid`` ``(B, F, Hq, Wq)`` bool marks the valid future tokens V (zero weight elsewhere);
    samples with ``has_mask[b] = False`` (or no mask at all) get uniform weights.
    """
    valid_f = valid.float()
    if mask_tokens is None:
        raw = torch.ones_like(valid_f)
    else:
        if mask_tokens.shape != valid.shape:
            raise TrainingInputError(
                f"mask tokens {tuple(mask_tokens.shape)} vs valid {tuple(valid.shape)}: "
                "expected equal"
            )
        raw = 1.0 + (lambda_mask - 1.0) * mask_tokens.float()
        if has_mask is not None:
            if has_mask.numel() != raw.shape[0]:
                # One flag would otherwise broadcast over the whole batch.
                raise TrainingInputError(
                    f"has_mask has shape {tuple(has_mask.shape)}; expected ({raw.shape[0]},), "
                    "one flag per sample"
                )
            keep = has_mask.to(raw.device).bool().view(-1, *([1] * (raw.ndim - 1)))
            raw = torch.where(keep, raw, torch.ones_like(raw))
    raw = raw * valid_f
    dims = tuple(range(1, raw.ndim))
    count = valid_f.sum(dim=dims, keepdim=True).clamp_min(1.0)
    mean = raw.sum(dim=dims, keepdim=True) / count
    return raw / mean.clamp_min(1e-12)


def future_token_mask(batch: int, grid: tuple[int, int, int], device: torch.device | str = "cpu",
                      frame_valid: torch.Tensor | None = None) -> torch.Tensor:
    """Valid future tokens ``(B, F, Hq, Wq)``: every token but those of latent frame 0.

    ``frame_valid`` ``(B, F)`` bool can mark padded latent frames invalid as well.
    """
    f, h, w = grid
    valid = torch.ones(batch, f, h, w, dtype=torch.bool, device=device)
    valid[:, 0] = False
    if frame_valid is not None:
        valid &= frame_valid.to(device).bool().view(batch, f, 1, 1)
    return valid


# 3. Losses ----------------------------------------------------------------------------------------


def per_token_error(
    pred: torch.Tensor, target: torch.Tensor, patch: tuple[int, int, int]
) -> torch.Tensor:
    """ell_i^FM: squared error averaged over channels and the token's patch: ``(B, F', H', W')``."""
    if pred.shape != target.shape or pred.ndim != 5:
        raise TrainingInputError(
            f"prediction {tuple(pred.shape)} vs target {tuple(target.shape)}: "
            "expected equal (B, C, F, H, W)"
        )
    sq = (pred.float() - target.float()).pow(2).mean(dim=1)  # (B, F, H, W)
    return F.avg_pool3d(sq.unsqueeze(1), kernel_size=patch).squeeze(1)


def flow_matching_loss(error: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Eq. 7: ``(1/|V|) sum_i w_i ell_i`` per sample, averaged over the batch.

    ``weights`` come from :func:`object_token_weights` (zero outside V, mean 1 over V).
    """
    if error.shape != weights.shape:
        raise TrainingInputError(
            f"error {tuple(error.shape)} vs weights {tuple(weights.shape)}: expected equal"
        )
    dims = tuple(range(1, error.ndim))
    count = (weights > 0).float().sum(dim=dims).clamp_min(1.0)
    return ((weights * error).sum(dim=dims) / count).mean()


def paired_difference_loss(
    pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, patch: tuple[int, int, int]
) -> torch.Tensor:
    """The paired-plan term (not in the paper): eq. 7 on the difference of two clips' errors.

    Rows 2i and 2i + 1 of the batch are a pair: two plans from one start, noised with the same
    noise and sigma. Their velocity errors share whatever does not depend on the plan; the
    difference ``(v_hat_a - v_a) - (v_hat_b - v_b)`` keeps the plan-dependent part only, so a
    small effect of the action (a gripper that closes early, 80 pixels of a cube that stays) is
    not outweighed by the error the two clips share. Tokens are weighted as in eq. 7 with the mean
    of the pair's weights. Where the future is determined by the start and the plan (as in the
    simulator), the exact velocity makes this term and eq. 7 zero together, so it does not move
    their optimum.
    """
    if pred.shape != target.shape or pred.ndim != 5 or pred.shape[0] % 2:
        raise TrainingInputError(
            f"paired term: prediction {tuple(pred.shape)} vs target {tuple(target.shape)}: "
            "expected equal (2n, C, F, H, W), pairs in rows 2i and 2i + 1")
    residual = pred.float() - target.float()
    diff = residual[0::2] - residual[1::2]
    err = F.avg_pool3d(diff.pow(2).mean(dim=1).unsqueeze(1), kernel_size=patch).squeeze(1)
    return flow_matching_loss(err, 0.5 * (weights[0::2] + weights[1::2]))


def depth_latent_loss(
    pred: torch.Tensor, target: torch.Tensor, has_depth: torch.Tensor | None = None
) -> torch.Tensor:
    """Section 3.3: ``|z^d|^-1 ||z_hat^d - z^d||^2`` per sample, averaged over samples with depth.

    Returns a zero that still depends on ``pred`` when no sample has depth, so every rank of a
    DDP run sees the same graph.
    """
    if pred.shape != target.shape:
        raise TrainingInputError(
            f"depth prediction {tuple(pred.shape)} vs target {tuple(target.shape)}: expected equal"
        )
    per_sample = (pred.float() - target.float()).pow(2).flatten(1).mean(dim=1)
    if has_depth is None:
        return per_sample.mean()
    if tuple(has_depth.shape) != (pred.shape[0],):
        # A (B, 1) flag would broadcast against the (B,) losses into a (B, B) sum.
        raise TrainingInputError(
            f"has_depth has shape {tuple(has_depth.shape)}; expected ({pred.shape[0]},), one "
            "flag per sample"
        )
    keep = has_depth.to(per_sample.device).float()
    return (per_sample * keep).sum() / keep.sum().clamp_min(1.0)
