"""Time synchronisation: message stamps -> which message(s) each frame of the fps grid uses.

A frame at time t takes, per policy: ``hold`` the last message at or before t; ``nearest`` the
closest message; ``linear`` the two messages around t, blended (quaternions by slerp). The *age*
of a frame is the distance from t to the message used (for linear, to the farther of the two);
a frame whose age exceeds the stream's limit is *stale*. Statistics per stream: max age, frames
that re-use the previous frame's message (held), frames blended from two (interpolated),
messages inside the episode that no frame used (dropped), stale frames, and messages inside the
episode left out because the next one on the topic has the same stamp (duplicates).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from dreamx_phi_ros.lerobot.errors import BagError
from dreamx_phi_ros.lerobot.topics import Policy


@dataclass(frozen=True, kw_only=True, slots=True)
class Selection:
    """Per grid frame: the lower and upper message index, blend weight, age in seconds."""

    lo: np.ndarray
    hi: np.ndarray
    weight: np.ndarray
    age_s: np.ndarray


@dataclass(kw_only=True, slots=True)
class StreamReport:
    """Synchronisation figures of one stream in one episode (written to the JSON report)."""

    topic: str
    policy: str
    messages: int
    max_age_s: float
    held: int
    interpolated: int
    dropped: int
    stale: int
    duplicates: int = 0
    fallback: int = 0

    def to_dict(self) -> dict[str, object]:
        """Plain JSON-ready dict; ``max_age_s`` is None when no frame had a message of the stream
        (an infinite age, which strict JSON cannot hold)."""
        data = asdict(self)
        if not math.isfinite(self.max_age_s):
            data["max_age_s"] = None
        return data


def check_monotonic(stamps_ns: np.ndarray, topic: str, source: str) -> np.ndarray:
    """Raise on stamps that go backwards; returns the indices that keep the last of equal stamps."""
    if stamps_ns.size == 0:
        return np.zeros(0, dtype=np.int64)
    steps = np.diff(stamps_ns)
    back = np.flatnonzero(steps < 0)
    if back.size:
        i = int(back[0])
        raise BagError(
            f"non-monotonic {source} stamps on {topic}: message {i + 1} is stamped "
            f"{stamps_ns[i + 1] * 1e-9:.9f} s, before message {i} at {stamps_ns[i] * 1e-9:.9f} s "
            f"({back.size} backward step(s)); use stamp: receive for this stream or fix the "
            "recorder"
        )
    keep = np.ones(stamps_ns.size, dtype=bool)
    keep[:-1] = steps > 0
    return np.flatnonzero(keep)


TOLERANCE_NS = 1_000
"""Stamps this close to a frame time count as exactly at it (rounding of recorded clocks)."""


def select(
    stamps_ns: np.ndarray, grid_ns: np.ndarray, policy: Policy, tol_ns: int = TOLERANCE_NS
) -> Selection:
    """Which message(s) each grid time uses (stamps strictly increasing)."""
    s = stamps_ns.astype(np.int64)
    t = grid_ns.astype(np.int64)
    m = s.size
    if m == 0:
        zeros = np.zeros(t.size, dtype=np.int64)
        return Selection(lo=zeros, hi=zeros, weight=np.zeros(t.size), age_s=np.full(t.size, np.inf))
    before = np.searchsorted(s, t + tol_ns, side="right") - 1  # last at or before t (-1: none)
    if policy == "hold":
        lo = np.clip(before, 0, m - 1)
        age = np.where(before >= 0, np.maximum(t - s[lo], 0) * 1e-9, np.inf)
        return Selection(lo=lo, hi=lo, weight=np.zeros(t.size), age_s=age)
    after = np.minimum(before + 1, m - 1)
    lo_c = np.clip(before, 0, m - 1)
    if policy == "nearest":
        d_lo = np.abs(t - s[lo_c])
        d_hi = np.abs(s[after] - t)
        idx = np.where((before >= 0) & (d_lo <= d_hi), lo_c, after)
        return Selection(lo=idx, hi=idx, weight=np.zeros(t.size), age_s=np.abs(t - s[idx]) * 1e-9)
    # linear
    inside = (before >= 0) & (before + 1 < m)
    exact = (before >= 0) & (np.abs(s[lo_c] - t) <= tol_ns)
    blend = inside & ~exact
    hi = np.where(blend, after, lo_c)
    span = np.maximum(s[hi] - s[lo_c], 1)
    weight = np.where(blend, np.clip((t - s[lo_c]) / span, 0.0, 1.0), 0.0)
    age = np.where(
        before < 0,
        np.inf,
        np.where(blend, np.maximum(t - s[lo_c], s[hi] - t), np.abs(t - s[lo_c])) * 1e-9,
    )
    return Selection(lo=lo_c, hi=hi, weight=weight, age_s=age)


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise spherical interpolation of unit quaternions [x, y, z, w] (N, 4) by weights (N,);
    the result has w >= 0, like every quaternion the converter writes."""
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-6
    safe = np.where(small, 1.0, sin)
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / safe)
    b = np.where(small, w, np.sin(w * theta) / safe)
    out = a[:, None] * q0 + b[:, None] * q1
    out = np.where(out[:, 3:4] < 0, -out, out)  # same rotation; the sign a rotation matrix gives
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def apply(values: np.ndarray, sel: Selection, quat_slices: tuple[slice, ...] = ()) -> np.ndarray:
    """Resample message values (M, D) onto the grid (N, D) with a selection."""
    lo, hi, w = values[sel.lo], values[sel.hi], sel.weight[:, None]
    out = lo * (1.0 - w) + hi * w
    for sl in quat_slices:
        out[:, sl] = slerp(lo[:, sl], hi[:, sl], sel.weight)
    return out


def report(
    topic: str,
    policy: str,
    stamps_ns: np.ndarray,
    grid_ns: np.ndarray,
    sel: Selection,
    max_age_s: float,
    duplicate_stamps_ns: np.ndarray | None = None,
) -> StreamReport:
    """The synchronisation figures of one stream over one episode's grid; ``duplicate_stamps_ns``
    are the stamps of the messages :func:`check_monotonic` left out (equal to the next one's)."""
    used = np.union1d(sel.lo, sel.hi[sel.weight > 0])
    n = grid_ns.size
    held = int(np.sum((sel.lo[1:] == sel.lo[:-1]) & (sel.weight[1:] == 0))) if n > 1 else 0
    margin = int(max_age_s * 1e9)
    def within(stamps: np.ndarray) -> np.ndarray:
        return (stamps >= grid_ns[0] - margin) & (stamps <= grid_ns[-1] + TOLERANCE_NS)

    inside = np.flatnonzero(within(stamps_ns))
    duplicates = 0 if duplicate_stamps_ns is None else int(within(duplicate_stamps_ns).sum())
    finite = sel.age_s[np.isfinite(sel.age_s)]
    return StreamReport(
        topic=topic,
        policy=policy,
        messages=int(inside.size),
        max_age_s=float(finite.max()) if finite.size else float("inf"),
        held=held,
        interpolated=int(np.sum(sel.weight > 0)),
        dropped=int(np.setdiff1d(inside, used).size),
        stale=int(np.sum(sel.age_s > max_age_s)),
        duplicates=duplicates,
    )
