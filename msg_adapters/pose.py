"""geometry_msgs Pose / PoseStamped / PoseArray <-> SE(3) matrices (float64, shape (..., 4, 4)).

Quaternion convention: ROS order (x, y, z, w), Hamilton product, active rotation of the child
frame's axes expressed in the parent frame; a pose maps child coordinates to parent ones,
``p_parent = T @ p_child``. Policy: a quaternion with a NaN/inf component, or whose norm is more
than ``norm_tolerance`` away from 1, is rejected; a near-unit one is normalised. Quaternions
written back have w >= 0 (q and -q are the same rotation).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from msg_adapters.errors import PoseError
from msg_adapters.flavour import Flavour, make
from msg_adapters.header import copy_header, make_header

DEFAULT_NORM_TOLERANCE = 1e-3
DEFAULT_RIGID_TOLERANCE = 1e-6
Float64Array = npt.NDArray[np.float64]


def quaternions_to_rotations(
    quaternions: npt.ArrayLike, *, norm_tolerance: float = DEFAULT_NORM_TOLERANCE, what: str = "pose",
    names: Sequence[str] | None = None,
) -> Float64Array:
    """(..., 4) quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices, after the policy check.

    An error names the bad quaternion as ``what[i]`` (its flat index), or ``what names[i]``.
    """
    q = np.asarray(quaternions, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise PoseError(f"{what}: quaternions must have shape (..., 4), got {q.shape}")
    if names is not None and len(names) != q.size // 4:
        raise ValueError(f"{len(names)} names for {q.size // 4} quaternions")

    def orientation(index: int) -> str:
        return f"{what}[{index}].orientation" if names is None else f"{what} {names[index]}: orientation"

    finite = np.isfinite(q).all(axis=-1)
    if not finite.all():
        index = int(np.flatnonzero(~finite.reshape(-1))[0])
        raise PoseError(
            f"{orientation(index)} has a NaN or infinite component "
            f"{q.reshape(-1, 4)[index].tolist()}; expected a finite unit quaternion (x, y, z, w)"
        )
    norms = np.linalg.norm(q, axis=-1)
    bad = np.abs(norms - 1.0) > norm_tolerance
    if bad.any():
        index = int(np.flatnonzero(bad.reshape(-1))[0])
        raise PoseError(
            f"{orientation(index)} has norm {norms.reshape(-1)[index]:.6g}; expected a unit "
            f"quaternion (|norm - 1| <= {norm_tolerance})"
        )
    x, y, z, w = np.moveaxis(q / norms[..., None], -1, 0)
    rotation = np.empty((*q.shape[:-1], 3, 3), dtype=np.float64)
    rotation[..., 0, 0] = 1 - 2 * (y * y + z * z)
    rotation[..., 0, 1] = 2 * (x * y - z * w)
    rotation[..., 0, 2] = 2 * (x * z + y * w)
    rotation[..., 1, 0] = 2 * (x * y + z * w)
    rotation[..., 1, 1] = 1 - 2 * (x * x + z * z)
    rotation[..., 1, 2] = 2 * (y * z - x * w)
    rotation[..., 2, 0] = 2 * (x * z - y * w)
    rotation[..., 2, 1] = 2 * (y * z + x * w)
    rotation[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return rotation


def rotations_to_quaternions(rotations: npt.ArrayLike) -> Float64Array:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w) with w >= 0.

    Shepperd's method: pick the largest of (trace, R00, R11, R22) as the pivot for stability.
    """
    r = np.asarray(rotations, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    candidates = np.stack([m00 + m11 + m22, m00, m11, m22], axis=-1)
    pivot = np.argmax(candidates, axis=-1)
    q = np.empty((*r.shape[:-2], 4), dtype=np.float64)
    # Each branch computes (x, y, z, w) from the pivot's 4*component = 2*sqrt(1 + ...).
    branches = [
        (1 + m00 + m11 + m22, lambda s: (r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                                          r[..., 1, 0] - r[..., 0, 1], 0.25 * s * s)),
        (1 + m00 - m11 - m22, lambda s: (0.25 * s * s, r[..., 0, 1] + r[..., 1, 0],
                                          r[..., 0, 2] + r[..., 2, 0], r[..., 2, 1] - r[..., 1, 2])),
        (1 - m00 + m11 - m22, lambda s: (r[..., 0, 1] + r[..., 1, 0], 0.25 * s * s,
                                          r[..., 1, 2] + r[..., 2, 1], r[..., 0, 2] - r[..., 2, 0])),
        (1 - m00 - m11 + m22, lambda s: (r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1],
                                          0.25 * s * s, r[..., 1, 0] - r[..., 0, 1])),
    ]
    for index, (radicand, components) in enumerate(branches):
        s = 2.0 * np.sqrt(np.maximum(radicand, 1e-300))  # s = 4 * pivot component, so it is s²/4 / s
        values = np.stack(components(s), axis=-1) / s[..., None]
        q = np.where((pivot == index)[..., None], values, q)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def check_rigid(
    matrices: npt.ArrayLike, *, tolerance: float = DEFAULT_RIGID_TOLERANCE, what: str = "matrix"
) -> Float64Array:
    """Return ``matrices`` as (..., 4, 4) float64 after checking each is a finite rigid transform."""
    m = np.asarray(matrices, dtype=np.float64)
    if m.shape[-2:] != (4, 4):
        raise PoseError(f"{what}: expected shape (..., 4, 4), got {m.shape}")
    if not np.isfinite(m).all():
        raise PoseError(f"{what}: contains NaN or infinite values; expected a finite SE(3) matrix")
    bottom = np.abs(m[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0)
    if bottom > tolerance:
        raise PoseError(f"{what}: last row must be [0, 0, 0, 1] (max deviation {bottom:.3g})")
    rotation = m[..., :3, :3]
    gram = np.swapaxes(rotation, -1, -2) @ rotation
    orthogonality = np.abs(gram - np.eye(3)).max(initial=0.0)
    if orthogonality > tolerance or (np.linalg.det(rotation) <= 0).any():
        raise PoseError(
            f"{what}: rotation block is not orthonormal with det +1 (max |RᵀR - I| = "
            f"{orthogonality:.3g}, tolerance {tolerance})"
        )
    return m


def compose(positions: npt.ArrayLike, quaternions: npt.ArrayLike, *,
            norm_tolerance: float = DEFAULT_NORM_TOLERANCE, what: str = "pose",
            names: Sequence[str] | None = None) -> Float64Array:
    """(..., 3) positions and (..., 4) quaternions -> (..., 4, 4) SE(3) matrices.

    An error names the bad pose as ``what[i]`` (its flat index), or ``what names[i]``.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise PoseError(f"{what}: positions of shape {p.shape}; expected (..., 3)")
    if names is not None and len(names) != p.size // 3:
        raise ValueError(f"{len(names)} names for {p.size // 3} positions")
    finite = np.isfinite(p).all(axis=-1).reshape(-1)
    if not finite.all():
        index = int(np.flatnonzero(~finite)[0])
        where = f"{what}[{index}].position" if names is None else f"{what} {names[index]}: position"
        raise PoseError(
            f"{where} has a NaN or infinite component {p.reshape(-1, 3)[index].tolist()}; "
            "expected finite metres"
        )
    rotation = quaternions_to_rotations(quaternions, norm_tolerance=norm_tolerance, what=what,
                                        names=names)
    if rotation.shape[:-2] != p.shape[:-1]:
        raise PoseError(f"{what}: {p.shape[:-1]} positions for {rotation.shape[:-2]} "
                        "quaternions; expected one of each")
    m = np.zeros((*p.shape[:-1], 4, 4), dtype=np.float64)
    m[..., :3, :3] = rotation
    m[..., :3, 3] = p
    m[..., 3, 3] = 1.0
    return m


def _pose_vector(pose: Any) -> list[float]:
    p, q = pose.position, pose.orientation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def pose_to_matrix(pose: Any, *, norm_tolerance: float = DEFAULT_NORM_TOLERANCE) -> Float64Array:
    """A ``geometry_msgs/Pose`` as a (4, 4) SE(3) matrix."""
    v = np.asarray(_pose_vector(pose), dtype=np.float64)
    return compose(v[:3], v[3:], norm_tolerance=norm_tolerance, what="Pose")


def posestamped_to_matrix(msg: Any, *, norm_tolerance: float = DEFAULT_NORM_TOLERANCE
                          ) -> Float64Array:
    """A ``geometry_msgs/PoseStamped``'s pose as a (4, 4) matrix (the header is the caller's)."""
    v = np.asarray(_pose_vector(msg.pose), dtype=np.float64)
    return compose(v[:3], v[3:], norm_tolerance=norm_tolerance, what="PoseStamped.pose")


def posearray_to_matrices(
    msg: Any, *, norm_tolerance: float = DEFAULT_NORM_TOLERANCE, allow_empty: bool = False
) -> Float64Array:
    """A ``geometry_msgs/PoseArray`` as an (N, 4, 4) array; an empty array is an error by default."""
    poses: Sequence[Any] = msg.poses
    if len(poses) == 0 and not allow_empty:
        raise PoseError("PoseArray.poses is empty; expected at least one pose")
    v = np.asarray([_pose_vector(p) for p in poses], dtype=np.float64).reshape(-1, 7)
    return compose(v[:, :3], v[:, 3:], norm_tolerance=norm_tolerance, what="PoseArray.poses")


def _matrices_to_vectors(matrices: npt.ArrayLike, what: str) -> Float64Array:
    m = check_rigid(matrices, what=what)
    return np.concatenate([m[..., :3, 3], rotations_to_quaternions(m[..., :3, :3])], axis=-1)


def _make_pose(v: Float64Array, flavour: Flavour) -> Any:
    x, y, z, qx, qy, qz, qw = (float(c) for c in v)
    return make("geometry_msgs/msg/Pose", flavour,
                position=make("geometry_msgs/msg/Point", flavour, x=x, y=y, z=z),
                orientation=make("geometry_msgs/msg/Quaternion", flavour, x=qx, y=qy, z=qz, w=qw))


def matrix_to_pose(matrix: npt.ArrayLike, *, flavour: Flavour = "rclpy") -> Any:
    """A (4, 4) rigid transform as a ``geometry_msgs/Pose``."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise PoseError(f"matrix: expected shape (4, 4), got {m.shape}")
    return _make_pose(_matrices_to_vectors(m, "matrix"), flavour)


def matrix_to_posestamped(
    matrix: npt.ArrayLike, *, header: Any = None, frame_id: str = "", stamp_ns: int = 0,
    flavour: Flavour = "rclpy",
) -> Any:
    """A (4, 4) rigid transform as a ``geometry_msgs/PoseStamped``."""
    head = (copy_header(header, flavour) if header is not None
            else make_header(stamp_ns, frame_id, flavour))
    return make("geometry_msgs/msg/PoseStamped", flavour, header=head,
                pose=matrix_to_pose(matrix, flavour=flavour))


def matrices_to_posearray(
    matrices: npt.ArrayLike, *, header: Any = None, frame_id: str = "", stamp_ns: int = 0,
    flavour: Flavour = "rclpy",
) -> Any:
    """An (N, 4, 4) array of rigid transforms as a ``geometry_msgs/PoseArray``."""
    m = np.asarray(matrices, dtype=np.float64)
    if m.ndim != 3:
        raise PoseError(f"matrices: expected shape (N, 4, 4), got {m.shape}")
    vectors = _matrices_to_vectors(m, "matrices")
    head = (copy_header(header, flavour) if header is not None
            else make_header(stamp_ns, frame_id, flavour))
    return make("geometry_msgs/msg/PoseArray", flavour, header=head,
                poses=[_make_pose(v, flavour) for v in vectors])
