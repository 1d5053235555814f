"""The node's pure core: plan assembly, plan validation, the batching queue, counters.

A plan arrives in parts on separate topics: one ``PoseArray`` per configured arm and one
``JointTrajectory`` for the grippers, all carrying the same ``header.stamp`` (the time of planned
pose 0). :class:`PlanAssembler` matches the parts by stamp, times out plans whose parts do not all
arrive (refusing them), refuses a stamp whose part arrives twice, and validates a complete plan into a
:class:`Plan` of model-ready arrays (arms ordered ``[left, right]``; an arm that is not configured
gets identity poses and gripper 0, as the paper's single-arm convention says). For
``timeout_s`` after a plan is refused or served, parts with its stamp are ignored
(:class:`IgnoredPartError`). :class:`PlanQueue` holds complete plans until the model is free,
drops plans that waited too long and hands out batches of plans that share a horizon.
:class:`ObservationMemory` keeps the last camera images by stamp, so that each plan is predicted
from the image it was planned from.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np
import numpy.typing as npt

from dreamx_phi_ros.predictor.api import ARM_NAMES
from dreamx_phi_ros.predictor.convert import InputError

#: Relative tolerance on the plan period (spacing of ``time_from_start``) against the parameter.
PERIOD_TOLERANCE = 0.01
#: Gripper openings may overshoot [0, 1] by this much (then they are clipped); beyond, rejected.
GRIPPER_TOLERANCE = 1e-3

#: Most refused (and most served) plan stamps remembered at once; each is remembered for
#: ``AssemblyConfig.timeout_s`` only, so this bounds memory under a flood of plans.
RECENT_MEMORY = 1024


class IgnoredPartError(InputError):
    """A part for a plan refused or served less than ``timeout_s`` ago: counted, not a new plan.

    ``reason`` is ``rejected_plan`` or ``served_plan``.
    """


@dataclass(frozen=True, slots=True)
class ArmPart:
    """One arm's planned TCP poses in the world frame."""

    frame_id: str
    poses: npt.NDArray[np.float64]  # (T, 4, 4)


@dataclass(frozen=True, slots=True)
class GripperPart:
    """The gripper trajectory: joint names, openings (T, J) and time_from_start (T,)."""

    names: tuple[str, ...]
    positions: npt.NDArray[np.float64]
    times_s: npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Plan:
    """A complete, validated plan, ready for the model."""

    stamp_ns: int
    """Time of planned pose 0 (the observation's time)."""
    period_ns: int
    """Spacing of the planned poses; predicted frame k is at ``stamp_ns + k * period_ns``."""
    poses: npt.NDArray[np.float64]
    """(arms, T, 4, 4) world-frame TCP poses, arms ordered [left, right]."""
    grippers: npt.NDArray[np.float64]
    """(arms, T) openings in [0, 1]."""
    received_s: float
    """Monotonic time at which the last part arrived (plan age is measured from here)."""

    @property
    def horizon(self) -> int:
        return int(self.poses.shape[1])

    def frame_stamps_ns(self) -> list[int]:
        """The predicted time of each frame: plan stamp + k * period."""
        return [self.stamp_ns + k * self.period_ns for k in range(self.horizon)]


@dataclass(frozen=True, kw_only=True, slots=True)
class AssemblyConfig:
    """Rules a plan must follow to be served."""

    arms: tuple[str, ...] = ARM_NAMES
    """Arms whose PoseArray is part of a plan (a subset of [left, right])."""
    period_s: float = 0.1
    """Expected spacing of planned poses (the model's frame period)."""
    max_frames: int = 17
    """Longest horizon T accepted (the node's ``max_horizon``: by default the model's
    ``max_frames``; longer plans are chained)."""
    min_frames: int = 2
    """Shortest horizon T accepted (pose 0 plus at least one future pose)."""
    frame_id: str = "world"
    """Required ``header.frame_id`` of the plans; empty accepts any, if all parts agree."""
    timeout_s: float = 0.5
    """A partial plan whose first part is older than this is dropped; a refused or served plan's
    stamp is remembered this long (its later parts are ignored, then the stamp is free again)."""
    max_pending: int = 64
    """Most partial plans kept at once; beyond, the oldest is dropped."""

    def __post_init__(self) -> None:
        if not self.arms or len(set(self.arms)) != len(self.arms) or any(
            a not in ARM_NAMES for a in self.arms
        ):
            raise ValueError(
                f"AssemblyConfig.arms={self.arms!r}: expected distinct names from {ARM_NAMES}"
            )
        if not self.period_s > 0:
            raise ValueError(f"AssemblyConfig.period_s={self.period_s}: expected > 0")
        if not 1 <= self.min_frames <= self.max_frames:
            raise ValueError(
                f"AssemblyConfig.min_frames={self.min_frames}, max_frames={self.max_frames}: "
                "expected 1 <= min_frames <= max_frames"
            )
        if not self.timeout_s > 0:
            raise ValueError(f"AssemblyConfig.timeout_s={self.timeout_s}: expected > 0")
        if self.max_pending < 1:
            raise ValueError(f"AssemblyConfig.max_pending={self.max_pending}: expected >= 1")


@dataclass(slots=True)
class _Pending:
    first_s: float
    arms: dict[str, ArmPart] = field(default_factory=dict)
    gripper: GripperPart | None = None


@dataclass(slots=True)
class _RecentStamps:
    """Stamps added less than ``window_s`` ago (at most ``limit``, the oldest forgotten first)."""

    window_s: float
    limit: int = RECENT_MEMORY
    since_s: dict[int, float] = field(default_factory=dict)  # insertion order = time order

    def add(self, stamp: int, now_s: float) -> None:
        self.since_s.pop(stamp, None)
        self.since_s[stamp] = now_s
        self.forget(now_s)

    def holds(self, stamp: int, now_s: float) -> bool:
        self.forget(now_s)
        return stamp in self.since_s

    def forget(self, now_s: float) -> None:
        """Forget the stamps older than the window, and the oldest beyond ``limit``."""
        while self.since_s:
            stamp, since_s = next(iter(self.since_s.items()))
            if now_s - since_s <= self.window_s and len(self.since_s) <= self.limit:
                return
            del self.since_s[stamp]


class PlanAssembler:
    """Matches plan parts by ``header.stamp``.

    Not thread-safe: the node calls it only from its input callbacks and partial-plan timer, which
    share one mutually exclusive callback group (and its executor is single-threaded), so no two
    calls overlap.
    """

    def __init__(self, config: AssemblyConfig) -> None:
        self.config = config
        self._pending: dict[int, _Pending] = {}
        self._rejected = _RecentStamps(config.timeout_s)
        self._served = _RecentStamps(config.timeout_s)

    @property
    def pending(self) -> int:
        return len(self._pending)

    def add_arm(self, arm: str, stamp: int, part: ArmPart, now_s: float) -> Plan | None:
        """Add one arm's poses; returns the plan when this part completed it.

        Raises :class:`IgnoredPartError` for a part of a plan refused or served within ``timeout_s``,
        and :class:`InputError` when the part is refused (a second part for the arm is
        ``duplicate_part``) or completes an invalid plan.
        """
        if arm not in self.config.arms:
            raise InputError("unexpected_arm", f"plan for arm {arm!r}, configured arms are "
                             f"{list(self.config.arms)}")
        pending = self._slot(stamp, now_s, f"plan/{arm}")
        if arm in pending.arms:
            raise _duplicate(stamp, f"plan/{arm}")
        pending.arms[arm] = part
        return self._complete(stamp, now_s)

    def add_gripper(self, stamp: int, part: GripperPart, now_s: float) -> Plan | None:
        """Add the gripper trajectory; returns the plan when this part completed it (errors as
        :meth:`add_arm`)."""
        pending = self._slot(stamp, now_s, "plan/gripper")
        if pending.gripper is not None:
            raise _duplicate(stamp, "plan/gripper")
        pending.gripper = part
        return self._complete(stamp, now_s)

    def reject(self, stamp: int, now_s: float) -> None:
        """Forget a plan with a refused part; its parts are ignored for ``timeout_s`` from now."""
        self._pending.pop(stamp, None)
        self._rejected.add(stamp, now_s)

    def expire(self, now_s: float) -> list[int]:
        """Drop partial plans older than the timeout (and the oldest beyond ``max_pending``);
        they are refused, so their parts still to come are ignored for ``timeout_s``, not a new
        partial plan that would time out (and be counted) again."""
        self._rejected.forget(now_s)
        self._served.forget(now_s)
        expired = [s for s, p in self._pending.items() if now_s - p.first_s > self.config.timeout_s]
        overflow = len(self._pending) - len(expired) - self.config.max_pending
        if overflow > 0:
            rest = sorted(
                (p.first_s, s) for s, p in self._pending.items() if s not in set(expired)
            )
            expired += [s for _, s in rest[:overflow]]
        for stamp in expired:
            del self._pending[stamp]
            self._rejected.add(stamp, now_s)
        return expired

    def admit(self, stamp: int, topic: str, now_s: float) -> None:
        """Raise :class:`IgnoredPartError` when a part on ``topic`` with ``stamp`` is to be
        ignored: its plan was refused or served less than ``timeout_s`` ago. The node asks before
        it converts the message, so that a malformed part of such a plan is ignored as well, not
        refused (counted and noticed) a second time."""
        if stamp in self._pending:
            return
        window = f"less than plan_timeout={self.config.timeout_s} s ago"
        if self._rejected.holds(stamp, now_s):
            raise IgnoredPartError("rejected_plan", f"{topic} {stamp} ignored: plan {stamp} was "
                                   f"refused {window}; resend the corrected plan after that, or "
                                   "under a new stamp")
        if self._served.holds(stamp, now_s):
            raise IgnoredPartError("served_plan", f"{topic} {stamp} ignored: plan {stamp} was "
                                   f"complete {window}; give each plan its own header.stamp")

    def _slot(self, stamp: int, now_s: float, topic: str) -> _Pending:
        self.admit(stamp, topic, now_s)
        if stamp not in self._pending:
            self._pending[stamp] = _Pending(first_s=now_s)
        return self._pending[stamp]

    def _complete(self, stamp: int, now_s: float) -> Plan | None:
        pending = self._pending[stamp]
        if pending.gripper is None or len(pending.arms) < len(self.config.arms):
            return None
        del self._pending[stamp]
        plan = validate_plan(self.config, stamp, pending.arms, pending.gripper, now_s)
        self._served.add(stamp, now_s)
        return plan


def _duplicate(stamp: int, topic: str) -> InputError:
    return InputError("duplicate_part", f"plan {stamp}: a second {topic} part arrived; expected "
                      "one part per topic for each stamp (give each plan its own header.stamp)")


def validate_plan(
    config: AssemblyConfig,
    stamp: int,
    arms: dict[str, ArmPart],
    gripper: GripperPart,
    received_s: float,
) -> Plan:
    """Check a complete set of parts against the rules and build the model's arrays."""
    frame_ids = {part.frame_id for part in arms.values()}
    if len(frame_ids) > 1:
        raise InputError("mixed_frames", f"plan {stamp}: arms are in different frames "
                         f"{sorted(frame_ids)}; expected one frame")
    frame_id = frame_ids.pop()
    if config.frame_id and frame_id != config.frame_id:
        raise InputError("wrong_frame", f"plan {stamp}: poses are in frame {frame_id!r}, "
                         f"expected {config.frame_id!r}")
    lengths = {arm: int(part.poses.shape[0]) for arm, part in arms.items()}
    if len(set(lengths.values())) > 1:
        raise InputError("length_mismatch", f"plan {stamp}: arms have different lengths "
                         f"{lengths}; expected the same number of poses")
    horizon = next(iter(lengths.values()))
    if not config.min_frames <= horizon <= config.max_frames:
        reason = "too_long" if horizon > config.max_frames else "too_short"
        hint = (" (raise the max_horizon parameter to predict longer plans in chained windows)"
                if reason == "too_long" else "")
        raise InputError(reason, f"plan {stamp}: horizon of {horizon} poses; expected "
                         f"{config.min_frames} to {config.max_frames}{hint}")
    if gripper.positions.shape[0] != horizon:
        raise InputError("length_mismatch", f"plan {stamp}: gripper trajectory has "
                         f"{gripper.positions.shape[0]} points for {horizon} poses")
    missing = [a for a in config.arms if a not in gripper.names]
    if missing:
        raise InputError("bad_gripper", f"plan {stamp}: gripper joint_names {list(gripper.names)}"
                         f" lack the arms {missing}")
    expected = np.arange(horizon) * config.period_s
    tolerance = PERIOD_TOLERANCE * config.period_s
    if not np.allclose(gripper.times_s, expected, rtol=0.0, atol=tolerance):
        raise InputError(
            "bad_period",
            f"plan {stamp}: gripper time_from_start {np.round(gripper.times_s, 4).tolist()}; "
            f"expected k * {config.period_s} s (the plan_period parameter)",
        )
    poses = np.tile(np.eye(4), (len(ARM_NAMES), horizon, 1, 1))
    grippers = np.zeros((len(ARM_NAMES), horizon), dtype=np.float64)
    for index, arm in enumerate(ARM_NAMES):
        if arm not in config.arms:
            continue
        poses[index] = arms[arm].poses
        opening = gripper.positions[:, gripper.names.index(arm)]
        if (opening < -GRIPPER_TOLERANCE).any() or (opening > 1 + GRIPPER_TOLERANCE).any():
            raise InputError("bad_gripper", f"plan {stamp}: {arm} gripper openings span "
                             f"[{opening.min():.3f}, {opening.max():.3f}]; expected [0, 1]")
        grippers[index] = np.clip(opening, 0.0, 1.0)
    period_ns = round(config.period_s * 1e9)
    return Plan(stamp_ns=stamp, period_ns=period_ns, poses=poses, grippers=grippers,
                received_s=received_s)


class PlanQueue:
    """Complete plans waiting for the model; thread-safe.

    ``take`` returns the oldest plans that are still fresh, up to ``max_batch`` of them that share
    the first one's horizon (``predict_many`` needs one T), and the plans it dropped as stale.
    """

    def __init__(self, depth: int) -> None:
        if depth < 1:
            raise ValueError(f"PlanQueue depth={depth}: expected >= 1")
        self._plans: deque[Plan] = deque()
        self._depth = depth
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._plans)

    def push(self, plan: Plan) -> Plan | None:
        """Queue a plan; returns the oldest plan when it had to be dropped to make room."""
        with self._lock:
            dropped = self._plans.popleft() if len(self._plans) >= self._depth else None
            self._plans.append(plan)
            return dropped

    def take(self, now_s: float, max_age_s: float, max_batch: int) -> tuple[list[Plan], list[Plan]]:
        with self._lock:
            stale = [p for p in self._plans if now_s - p.received_s > max_age_s]
            fresh = [p for p in self._plans if now_s - p.received_s <= max_age_s]
            batch: list[Plan] = []
            rest: list[Plan] = []
            for plan in fresh:
                if len(batch) < max_batch and (not batch or plan.horizon == batch[0].horizon):
                    batch.append(plan)
                else:
                    rest.append(plan)
            self._plans = deque(rest)
            return batch, stale

    def put_back(self, plans: list[Plan]) -> list[Plan]:
        """Return taken plans to the front of the queue, in order (the model ran only part of a
        batch); returns the oldest ones that no longer fit, as :meth:`push` drops them."""
        with self._lock:
            self._plans.extendleft(reversed(plans))
            dropped: list[Plan] = []
            while len(self._plans) > self._depth:
                dropped.append(self._plans.popleft())
            return dropped


T = TypeVar("T")


class ObservationMemory(Generic[T]):
    """The last ``size`` camera observations, ordered by stamp; thread-safe.

    A plan's stamp is the time of its pose 0, the time of the observation it was planned from
    (`PredictorClient` stamps each candidate with the observation's stamp plus its index in ns).
    :meth:`at` gives the last observation at or before a stamp, so a rollout starts from that
    image even when newer ones arrived while the plan was made or waited for the model; a plan
    newer than every image gets the newest. A plan older than every kept image gets the newest
    too, flagged: its stamp is on another clock than the camera's (then no kept image is its
    observation, and the newest is what a node without memory would use), or its image has
    left the memory. An image older than the newest (out of order) is kept in stamp order; one
    with a stamp already kept replaces it. An image older than every kept one, or older than the
    newest by more than ``REORDER_GAPS`` typical gaps between kept images, means that the
    camera's clock went back (a simulator or a bag replay restarted): the memory starts over
    from it, rather than mixing two runs' images or dropping every new image until the clock
    passes the old ones.
    """

    REORDER_GAPS = 3

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"ObservationMemory size={size}: expected >= 1")
        self._size = size
        self._stamps: list[int] = []
        self._items: list[T] = []
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def add(self, stamp_ns: int, item: T) -> None:
        with self._lock:
            if self._went_back(stamp_ns):
                self._stamps.clear()
                self._items.clear()
            index = bisect.bisect_right(self._stamps, stamp_ns)
            if index and self._stamps[index - 1] == stamp_ns:
                self._items[index - 1] = item
                return
            self._stamps.insert(index, stamp_ns)
            self._items.insert(index, item)
            if len(self._items) > self._size:
                del self._stamps[0], self._items[0]

    def _went_back(self, stamp_ns: int) -> bool:
        if not self._stamps or stamp_ns < self._stamps[0]:
            return bool(self._stamps)
        if len(self._stamps) < 2:
            return False
        gaps = sorted(b - a for a, b in zip(self._stamps, self._stamps[1:], strict=False))
        return self._stamps[-1] - stamp_ns > self.REORDER_GAPS * gaps[len(gaps) // 2]

    def at(self, stamp_ns: int) -> tuple[T, bool] | None:
        """``(observation, kept)``: the last one at or before ``stamp_ns``; None when there is
        none at all. ``kept`` is False when ``stamp_ns`` precedes every kept observation: the
        newest one is given then."""
        with self._lock:
            return self._at(stamp_ns)

    def at_each(self, stamps_ns: list[int]) -> list[tuple[T, bool] | None]:
        """:meth:`at` for each stamp, all on one state of the memory: an image that arrives
        meanwhile cannot give plans that share an observation (a batch) two different ones."""
        with self._lock:
            return [self._at(stamp) for stamp in stamps_ns]

    def _at(self, stamp_ns: int) -> tuple[T, bool] | None:
        if not self._items:
            return None
        index = bisect.bisect_right(self._stamps, stamp_ns)
        if index == 0:
            return self._items[-1], False
        return self._items[index - 1], True


class Counters:
    """Named event counters, thread-safe, for /diagnostics."""

    def __init__(self) -> None:
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    def get(self, name: str) -> int:
        with self._lock:
            return self._counts.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))


class RateLimiter:
    """Lets one event per key through every ``period_s``; counts what it held back."""

    def __init__(self, period_s: float) -> None:
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: str, now_s: float) -> int | None:
        """None when suppressed, else the number of events suppressed since the last one."""
        with self._lock:
            last = self._last.get(key)
            if last is not None and now_s - last < self._period_s:
                self._held[key] = self._held.get(key, 0) + 1
                return None
            self._last[key] = now_s
            return self._held.pop(key, 0)


@dataclass(slots=True)
class LatencyWindow:
    """The last ``size`` latencies (seconds), for percentiles in diagnostics; thread-safe (the
    model thread adds, the diagnostics timer reads)."""

    size: int = 256
    values: deque[float] = field(default_factory=deque)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def add(self, value: float) -> None:
        with self._lock:
            self.values.append(value)
            while len(self.values) > self.size:
                self.values.popleft()

    def percentile(self, q: float) -> float:
        with self._lock:
            values = np.fromiter(self.values, float)
        return float(np.percentile(values, q)) if values.size else 0.0
