"""Action representation of DreamX-Phi (paper, section 3.2, eq. 1-2), in float64 NumPy.

Given per-arm end-effector poses G_t^k (world frame, 4x4) and gripper openings g_t^k in [0, 1]:

1. eq. 1: express every pose relative to the first pose of the reference arm (arm 1),
   Gbar_t^k = (G_1^1)^-1 G_t^k, so all arms share one frame and the global frame drops out;
2. eq. 2: gamma = max_{k,t} ||pbar_t^k - pbar_1^k||, s = gamma if gamma > epsilon else 1, and
   Gtilde_t^k = [Rbar_t^k, pbar_t^k / s; 0, 1];
3. invert: A_t^k = (Gtilde_t^k)^-1;
4. align A and g with the VAE latent frames (`align_to_latents`).

Horizon alignment (the convention every part of the model follows). Wan's causal VAE maps a video
of T = 4n + 1 frames to n + 1 latent frames: latent 0 encodes frame 0 alone (the observation), and
latent m >= 1 encodes frames 4m - 3 .. 4m. We give latent m the action of frame 4m, the last frame
of its chunk (so latent 0 gets the current pose, frame 0). A horizon T not of the form 4n + 1 is
padded up to the next 4n + 1 by holding the last pose and gripper value; the padded frames are
decoded and then cropped, so a caller always gets exactly T frames back. Example: T = 10 ->
padded to 13 frames -> latent frames 0, 1, 2, 3 carry the actions of frames 0, 4, 8, 12
(12 is the held frame 9).

A missing arm is represented by identity A and g = 0 (paper, end of section 3.2). If arm 1 itself
is missing, the first present arm is the reference of eq. 1; gamma runs over present arms only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from model.errors import ModelInputError

__all__ = [
    "ActionSequence",
    "action_representation",
    "align_to_latents",
    "invert_rigid",
    "latent_actions",
    "latent_frame_indices",
    "missing_arms",
    "padded_length",
    "pose_matrices",
    "quaternion_to_matrix",
    "with_gripper_offset",
]

F64 = NDArray[np.float64]
ArrayLikeF = NDArray[np.floating] | Sequence[float] | Sequence[Sequence[float]]


@dataclass(frozen=True, slots=True)
class ActionSequence:
    """A (arms, T, 4, 4) and g (arms, T), float64, plus what was used to build them."""

    A: F64
    """Inverted, normalised relative poses (eq. 2 and the inversion after it)."""
    g: F64
    """Gripper openings (0 for a missing arm)."""
    gamma: float
    """Motion amplitude of eq. 2 (before the epsilon rule)."""
    scale: float
    """s_gamma actually applied to the translations."""
    present: tuple[bool, ...]
    """Which arms were present."""


def quaternion_to_matrix(q: ArrayLikeF) -> F64:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in (x, y, z, w) order.

    Quaternions are normalised first; a (near) zero quaternion raises ModelInputError.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ModelInputError(
            f"quaternions: expected shape (..., 4) in (x, y, z, w) order, got {q.shape}"
        )
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(norm < 1e-12):
        raise ModelInputError("quaternions: every quaternion must be finite and non-zero")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    r = np.empty((*q.shape[:-1], 3, 3), dtype=np.float64)
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def pose_matrices(positions: ArrayLikeF, quaternions: ArrayLikeF) -> F64:
    """Homogeneous poses G (..., 4, 4) of eq. 1 from positions (..., 3) and xyzw quaternions."""
    p = np.asarray(positions, dtype=np.float64)
    r = quaternion_to_matrix(quaternions)
    if p.shape != r.shape[:-1]:
        raise ModelInputError(f"positions: expected shape {(*r.shape[:-2], 3)} to match the "
                              f"quaternions, got {p.shape}")
    g = np.zeros((*p.shape[:-1], 4, 4), dtype=np.float64)
    g[..., :3, :3] = r
    g[..., :3, 3] = p
    g[..., 3, 3] = 1.0
    return g


def invert_rigid(g: F64) -> F64:
    """Inverse of rigid transforms (..., 4, 4): [R^T, -R^T p; 0, 1] (exact for rotations R)."""
    r = g[..., :3, :3]
    p = g[..., :3, 3]
    out = np.zeros_like(g)
    rt = np.swapaxes(r, -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, p)
    out[..., 3, 3] = 1.0
    return out


def missing_arms(poses: F64, grippers: F64, *, atol: float = 0.0) -> tuple[bool, ...]:
    """Presence flags under the API convention: identity poses with g = 0 mean a missing arm."""
    eye = np.eye(4)
    return tuple(
        not (np.allclose(poses[k], eye, atol=atol, rtol=0.0)
             and np.all(np.abs(grippers[k]) <= atol))
        for k in range(poses.shape[0])
    )


def _check(poses: F64, grippers: F64) -> None:
    if poses.ndim != 4 or poses.shape[-2:] != (4, 4) or poses.shape[0] < 1 or poses.shape[1] < 1:
        raise ModelInputError(f"poses: expected shape (arms, T, 4, 4), got {poses.shape}")
    if grippers.shape != poses.shape[:2]:
        raise ModelInputError(f"grippers: expected shape {poses.shape[:2]} (arms, T) to match the "
                              f"poses, got {grippers.shape}")
    if not np.all(np.isfinite(poses)) or not np.all(np.isfinite(grippers)):
        raise ModelInputError("poses and grippers must be finite (found NaN or inf)")
    # invert_rigid (eq. 1 and the inversion) is the inverse of rigid transforms only.
    bottom = np.abs(poses[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    r = poses[..., :3, :3]
    ortho = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max()
    if bottom > 1e-6 or ortho > 1e-3 or np.min(np.linalg.det(r)) <= 0:
        raise ModelInputError(f"poses: expected rigid transforms (rotations orthonormal with det "
                              f"+1, bottom row [0, 0, 0, 1]); largest deviation "
                              f"{max(bottom, ortho):.3g}")


def action_representation(
    poses: ArrayLikeF,
    grippers: ArrayLikeF,
    *,
    present: Sequence[bool] | None = None,
    epsilon: float = 1e-6,
) -> ActionSequence:
    """Eq. 1-2 and the inversion, per frame (no temporal alignment).

    Args:
        poses: (arms, T, 4, 4) world-frame rigid end-effector poses G_t^k.
        grippers: (arms, T) openings g_t^k.
        present: presence flag per arm (default: all present). Missing arms get A = I, g = 0 and
            take no part in the reference or in gamma.
        epsilon: the threshold of eq. 2.

    Returns:
        ActionSequence with A (arms, T, 4, 4) and g (arms, T), float64.
    """
    G = np.asarray(poses, dtype=np.float64)
    g = np.asarray(grippers, dtype=np.float64)
    _check(G, g)
    arms = G.shape[0]
    flags = tuple(True for _ in range(arms)) if present is None else tuple(bool(p) for p in present)
    if len(flags) != arms:
        raise ModelInputError(f"present: expected {arms} flags (one per arm), got {len(flags)}")
    A = np.broadcast_to(np.eye(4), G.shape).copy()
    g_out = np.zeros_like(g)
    if not any(flags):
        return ActionSequence(A=A, g=g_out, gamma=0.0, scale=1.0, present=flags)
    ref = flags.index(True)
    # eq. 1: Gbar = (G_1^ref)^-1 G_t^k
    Gbar = np.einsum("ij,ktjl->ktil", invert_rigid(G[ref, 0]), G)
    # eq. 2: gamma over the present arms' displacement from their own first pose
    idx = [k for k in range(arms) if flags[k]]
    disp = Gbar[idx, :, :3, 3] - Gbar[idx, :1, :3, 3]
    gamma = float(np.max(np.linalg.norm(disp, axis=-1)))
    scale = gamma if gamma > epsilon else 1.0
    Gtilde = Gbar.copy()
    Gtilde[..., :3, 3] /= scale
    inv = invert_rigid(Gtilde)
    for k in idx:
        A[k] = inv[k]
        g_out[k] = g[k]
    return ActionSequence(A=A, g=g_out, gamma=gamma, scale=scale, present=flags)


def padded_length(num_frames: int, temporal_factor: int = 4) -> int:
    """Smallest length of the form factor * n + 1 that is >= num_frames."""
    if num_frames < 1:
        raise ModelInputError(f"horizon: expected at least 1 frame, got {num_frames}")
    n = -(-(num_frames - 1) // temporal_factor)
    return temporal_factor * n + 1


def latent_frame_indices(num_frames: int, temporal_factor: int = 4) -> NDArray[np.int64]:
    """For each latent frame, the (padded) video frame whose action it carries: 0, 4, 8, ...

    Indices >= num_frames point into the padding, i.e. hold the last frame.
    """
    return np.arange(0, padded_length(num_frames, temporal_factor), temporal_factor, dtype=np.int64)


def align_to_latents(A: F64, g: F64, temporal_factor: int = 4) -> tuple[F64, F64]:
    """Align per-frame A (arms, T, 4, 4) and g (arms, T) with the latent frames.

    Pads T up to the next 4n + 1 by holding the last frame, then takes frames 0, 4, 8, ...: latent 0
    is the observation (frame 0), latent m carries frame 4m.
    Returns (arms, n + 1, 4, 4) and (arms, n + 1).
    """
    T = A.shape[1]
    src = np.minimum(latent_frame_indices(T, temporal_factor), T - 1)
    return A[:, src].copy(), g[:, src].copy()


def with_gripper_offset(poses: ArrayLikeF, grippers: ArrayLikeF, offset_m: float) -> F64:
    """Poses (arms, T, 4, 4) with each TCP frame moved by g_t^k * ``offset_m`` along its own x
    axis (`ActionConfig.gripper_offset_m`; not in the paper): G_t^k Trans(g_t^k offset_m e_x)."""
    G = np.array(poses, dtype=np.float64)
    g = np.asarray(grippers, dtype=np.float64)
    _check(G, g)
    if offset_m:
        G[..., :3, 3] += G[..., :3, 0] * (g * offset_m)[..., None]
    return G


def latent_actions(
    poses: ArrayLikeF,
    grippers: ArrayLikeF,
    *,
    present: Sequence[bool] | None = None,
    epsilon: float = 1e-6,
    temporal_factor: int = 4,
    gripper_offset_m: float = 0.0,
) -> ActionSequence:
    """Eq. 1-2, inversion and latent alignment: A (arms, T_lat, 4, 4), g (arms, T_lat); with
    ``gripper_offset_m``, the poses are first moved by the opening (`with_gripper_offset`)."""
    if gripper_offset_m:
        poses = with_gripper_offset(poses, grippers, gripper_offset_m)
    seq = action_representation(poses, grippers, present=present, epsilon=epsilon)
    A, g = align_to_latents(seq.A, seq.g, temporal_factor)
    return ActionSequence(A=A, g=g, gamma=seq.gamma, scale=seq.scale, present=seq.present)
