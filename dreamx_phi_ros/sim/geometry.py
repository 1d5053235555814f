"""Rigid-body maths on plain numpy: quaternions (MuJoCo order w, x, y, z), slerp, 4x4 poses.

MuJoCo stores quaternions as (w, x, y, z); ROS messages as (x, y, z, w). Everything inside the
simulator uses MuJoCo order; :func:`wxyz_to_xyzw` is applied only where a pose leaves the simulator.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def quat_normalise(q: Array) -> Array:
    """Unit quaternion with a non-negative real part (a canonical sign, so outputs are stable)."""
    q = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(q))
    if n == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    q = q / n
    return -q if q[0] < 0 else q


def quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_conj(q: Array) -> Array:
    """Conjugate (the inverse of a unit quaternion)."""
    return np.array([q[0], -q[1], -q[2], -q[3]], dtype=np.float64)


def quat_from_axis_angle(axis: tuple[float, float, float], degrees: float) -> Array:
    """Rotation of ``degrees`` about ``axis`` (normalised here)."""
    v = np.asarray(axis, dtype=np.float64)
    v = v / np.linalg.norm(v)
    half = np.deg2rad(degrees) / 2.0
    return np.concatenate([[np.cos(half)], np.sin(half) * v])


def quat_to_matrix(q: Array) -> Array:
    """3x3 rotation matrix of a (w, x, y, z) quaternion."""
    w, x, y, z = quat_normalise(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: Array) -> Array:
    """(w, x, y, z) quaternion of a 3x3 rotation matrix (Shepperd's method, numerically safe)."""
    m = np.asarray(r, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return quat_normalise(np.array(q))


def slerp(a: Array, b: Array, u: float) -> Array:
    """Spherical linear interpolation from ``a`` (u = 0) to ``b`` (u = 1), shortest arc."""
    a = quat_normalise(a)
    b = quat_normalise(b)
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:  # nearly parallel: normalised lerp is exact to float precision here
        return quat_normalise(a + u * (b - a))
    theta = np.arccos(dot)
    return quat_normalise((np.sin((1 - u) * theta) * a + np.sin(u * theta) * b) / np.sin(theta))


def pose_matrix(pos: Array, quat_wxyz: Array) -> Array:
    """4x4 homogeneous transform from a position and a (w, x, y, z) quaternion."""
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(quat_wxyz)
    m[:3, 3] = pos
    return m


def wxyz_to_xyzw(q: Array) -> Array:
    """MuJoCo quaternion order to ROS order."""
    return np.array([q[1], q[2], q[3], q[0]], dtype=np.float64)


def compose(pa: Array, qa: Array, pb: Array, qb: Array) -> tuple[Array, Array]:
    """Pose a * b as (position, quaternion)."""
    return pa + quat_to_matrix(qa) @ pb, quat_normalise(quat_mul(qa, qb))


def inverse(p: Array, q: Array) -> tuple[Array, Array]:
    """Inverse pose of (p, q)."""
    qi = quat_conj(quat_normalise(q))
    return -(quat_to_matrix(qi) @ p), qi
