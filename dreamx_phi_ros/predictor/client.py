"""`PredictorClient`: ask a running predictor node what the camera will see for a plan.

A planner calls :meth:`PredictorClient.predict` (one plan) or :meth:`~PredictorClient.predict_many`
(candidates, sent at once for the node to batch) and gets :class:`Rollout` objects back.
Built on the node's topics only (docs/node.md): the client publishes the plan parts and waits for
the rollout's filmstrip and its completion notice on ``prediction/rollout``, matched by the plan's
stamp. Plans are identified by stamp, so a client never sends two plans with the same stamp:
a stamp it has used (in this call, an earlier one, or one that timed out) is moved on by 1 ns
until it is free (far below any plan period), so candidates sharing an observation time get
stamps 1 ns apart, and a late rollout of a timed-out plan cannot answer a later plan. The
returned :class:`Rollout` carries the stamp sent; filmstrips and notices for stamps nobody waits
for are ignored. Stamps are unique per client, not across clients: two clients that send plans
to one node under the same stamp collide (the node serves the first plan and ignores the
other's parts), so give each its own node namespace, or distinct stamps.

The client owns a private rclpy context and a spinning thread; use it as a context manager::

    with PredictorClient() as client:
        client.wait_for_predictor()
        client.set_instruction("put the cube in the box")
        rollouts = client.predict_many([plan_a, plan_b])
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from numbers import Integral, Real
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseArray
from rclpy.context import Context
from rclpy.exceptions import InvalidNamespaceException, InvalidNodeNameException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.predictor import output
from dreamx_phi_ros.predictor.api import ARM_NAMES
from dreamx_phi_ros.predictor.node import instruction_qos, qos_profile
from dreamx_phi_ros.predictor.spinning import SpinThread
from msg_adapters.errors import AdapterError
from msg_adapters.header import make_header
from msg_adapters.joints import arrays_to_jointtrajectory
from msg_adapters.pose import matrices_to_posearray

#: How many stamps a client remembers having sent (none of them is sent again).
STAMP_MEMORY = 4096


class PredictorError(DreamXError):
    """The predictor did not serve a plan."""


class PredictorTimeoutError(PredictorError):
    """No rollout arrived in time (node not running, not discovered, or too slow)."""


class PlanDroppedError(PredictorError):
    """The node refused or dropped the plan; ``reason`` is its diagnostics reason.

    Raised by :meth:`PredictorClient.predict_many` for the first dropped plan of the call, with
    ``index`` its position there and ``served`` the rollouts of the call's served plans by
    position, so that a planner can still rank those.
    """

    def __init__(self, stamp_ns: int, reason: str, detail: str) -> None:
        super().__init__(f"plan {stamp_ns} was dropped by the predictor ({reason}): {detail}")
        self.stamp_ns = stamp_ns
        self.reason = reason
        self.index = 0
        self.served: dict[int, Rollout] = {}


@dataclass(frozen=True, kw_only=True, slots=True)
class PlanRequest:
    """One candidate plan: per-arm world-frame TCP poses and gripper openings."""

    poses: Mapping[str, npt.NDArray[np.float64]]
    """arm name -> (T, 4, 4); pose 0 is the current state."""
    grippers: Mapping[str, npt.NDArray[np.float64]]
    """arm name -> (T,) openings in [0, 1]; same arms as ``poses``."""
    period_s: float | None = None
    """Seconds between planned poses; None = the node's (``plan_period_s`` on its
    ``prediction/info``, read by :meth:`PredictorClient.wait_for_predictor`)."""
    stamp_ns: int | None = None
    """Time of pose 0 (the observation's time): the node predicts from its camera image at or
    before this stamp (docs/node.md); None = the client's clock now."""
    frame_id: str = "world"

    def __post_init__(self) -> None:
        arms = set(self.poses)
        if not arms or not arms <= set(ARM_NAMES) or arms != set(self.grippers):
            raise PredictorError(f"PlanRequest arms: poses for {sorted(self.poses)}, grippers for "
                                 f"{sorted(self.grippers)}; expected the same arms from "
                                 f"{list(ARM_NAMES)}")
        shapes = {arm: (_shape(self.poses[arm], f"arm {arm!r} poses"),
                        _shape(self.grippers[arm], f"arm {arm!r} grippers")) for arm in sorted(arms)}
        first = next(iter(shapes.values()))[0]
        horizon = first[0] if first else 0
        for arm, (poses, grippers) in shapes.items():
            if poses != (horizon, 4, 4) or grippers != (horizon,) or horizon < 1:
                raise PredictorError(
                    f"PlanRequest arm {arm!r}: poses {poses}, grippers {grippers}; expected "
                    f"(T, 4, 4) and (T,) with T >= 1, the same T for every arm")
            if not (np.isfinite(self.poses[arm]).all() and np.isfinite(self.grippers[arm]).all()):
                raise PredictorError(f"PlanRequest arm {arm!r}: NaN or infinite poses or grippers")
        if self.period_s is not None and (
                not isinstance(self.period_s, Real) or not 0 < self.period_s < math.inf):
            raise PredictorError(f"PlanRequest.period_s={self.period_s!r}: expected a finite "
                                 "number of seconds > 0, or None for the predictor's own period")
        if self.stamp_ns is not None and (
                isinstance(self.stamp_ns, bool) or not isinstance(self.stamp_ns, Integral)
                or not 0 <= self.stamp_ns < 2**31 * 10**9):
            raise PredictorError(f"PlanRequest.stamp_ns={self.stamp_ns!r}: expected an integer "
                                 "number of nanoseconds >= 0 (a float stamp would not match the "
                                 "node's answer: round it, e.g. int(round(t * 1e9)))")

    @property
    def horizon(self) -> int:
        return int(np.shape(next(iter(self.poses.values())))[0])


def _shape(values: object, what: str) -> tuple[int, ...]:
    try:
        return tuple(np.asarray(values, dtype=np.float64).shape)
    except (TypeError, ValueError) as error:  # ragged lists, strings
        raise PredictorError(f"PlanRequest {what}: not a numeric array ({error})") from None


@dataclass(frozen=True, slots=True)
class Rollout:
    """The predicted frames of one plan."""

    plan_stamp_ns: int
    frames: npt.NDArray[np.uint8]
    """(T, H, W, 3) RGB; frame k shows the scene at ``stamps_ns[k]``."""
    stamps_ns: list[int]
    frame_id: str
    info: dict[str, str] = field(default_factory=dict)
    """The completion notice's values (latency_ms, model_ms, batch_size, ...)."""


@dataclass(slots=True)
class _Waiter:
    done: threading.Event = field(default_factory=threading.Event)
    strip: Image | None = None
    status: DiagnosticStatus | None = None


class PredictorClient:
    """Talks to a predictor node under ``namespace`` (see the module docstring)."""

    def __init__(self, *, namespace: str = "", node_name: str = "predictor_client",
                 timeout_s: float = 30.0, domain_id: int | None = None) -> None:
        self.timeout_s = timeout_s
        self._context = Context()
        rclpy.init(context=self._context, domain_id=domain_id)
        try:
            self._setup(namespace, node_name)
        except BaseException as error:  # the context must not outlive a client that failed
            rclpy.try_shutdown(context=self._context)
            if isinstance(error, (InvalidNodeNameException, InvalidNamespaceException)):
                raise PredictorError(f"PredictorClient: {error}") from None
            raise

    def _setup(self, namespace: str, node_name: str) -> None:
        self._node = Node(node_name, namespace=namespace, context=self._context)
        plan_qos = qos_profile("reliable", 64)
        self._arm_pubs = {arm: self._node.create_publisher(PoseArray, f"plan/{arm}", plan_qos)
                          for arm in ARM_NAMES}
        self._gripper_pub = self._node.create_publisher(JointTrajectory, "plan/gripper", plan_qos)
        self._instruction_pub = self._node.create_publisher(String, "instruction",
                                                            instruction_qos())
        out_qos = qos_profile("reliable", 256)
        # Kept to ask whether they matched the node's publishers (wait_for_predictor).
        self._strip_sub = self._node.create_subscription(Image, "prediction/filmstrip",
                                                         self._on_strip, out_qos)
        self._status_sub = self._node.create_subscription(DiagnosticStatus, "prediction/rollout",
                                                          self._on_status, out_qos)
        self._node.create_subscription(String, "prediction/info", self._on_info, instruction_qos())
        self._lock = threading.Lock()
        self._info: dict[str, Any] | None = None
        self._waiters: dict[int, _Waiter] = {}
        self._sent: OrderedDict[int, None] = OrderedDict()  # stamps sent, oldest first
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        # Not `executor.spin` in a thread: shutting that executor down while it spins destroys
        # its guard condition under the spinning thread (dreamx_phi_ros.predictor.spinning).
        self._spinner = SpinThread(self._executor, name="predictor-client").start()

    def __enter__(self) -> PredictorClient:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Stop spinning, then shut the executor down, destroy the node and the context."""
        self._spinner.stop(timeout_s=5.0)
        # A node is only destroyed once nothing spins it (destroying handles in use can block).
        if not self._spinner.is_alive():
            self._node.destroy_node()
        rclpy.try_shutdown(context=self._context)

    @property
    def info(self) -> dict[str, Any] | None:
        """The predictor's ``prediction/info`` (model, image size, horizon, ``plan_period_s``,
        arms), or None before it arrived."""
        with self._lock:
            return None if self._info is None else dict(self._info)

    def wait_for_predictor(self, timeout_s: float | None = None, arms: Sequence[str] = ("left",)
                           ) -> None:
        """Block until a predictor subscribes to our plans, publishes rollouts and its
        ``prediction/info`` has arrived."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        found = False
        while time.monotonic() < deadline:
            found = (all(self._arm_pubs[a].get_subscription_count() > 0 for a in arms)
                     and self._gripper_pub.get_subscription_count() > 0
                     # matched to our own subscriptions, not only seen on the graph: else
                     # the first rollouts could be published before they can reach us
                     and self._status_sub.get_publisher_count() > 0
                     and self._strip_sub.get_publisher_count() > 0)
            if found and self.info is not None:
                return
            time.sleep(0.01)
        waited = self.timeout_s if timeout_s is None else timeout_s
        if found:
            raise PredictorTimeoutError(f"a predictor serves {self._resolve('plan/gripper')} but "
                                        f"published no {self._resolve('prediction/info')} within "
                                        f"{waited} s; is it an older version of the node?")
        raise PredictorTimeoutError(f"no predictor node found on {self._resolve('plan/gripper')} "
                               f"within {waited} s; is it running in this "
                               "ROS_DOMAIN_ID and namespace?")

    def set_instruction(self, text: str) -> None:
        """Publish the instruction (transient-local: the node keeps the last one)."""
        self._instruction_pub.publish(String(data=text))

    def predict(self, plan: PlanRequest, timeout_s: float | None = None) -> Rollout:
        return self.predict_many([plan], timeout_s)[0]

    def predict_many(self, plans: Sequence[PlanRequest], timeout_s: float | None = None
                     ) -> list[Rollout]:
        """Send all plans at once (the node batches them) and wait for every rollout."""
        if not plans:
            return []
        periods = [self._period(plan) for plan in plans]  # raises before anything is sent
        stamps = self._stamps(plans)
        waiters = {stamp: _Waiter() for stamp in stamps}
        with self._lock:
            self._waiters.update(waiters)
        try:
            messages = [self._messages(stamp, plan, period)  # every plan's, before any is sent
                        for stamp, plan, period in zip(stamps, plans, periods, strict=True)]
            for arm_msgs, gripper_msg in messages:
                for arm, msg in arm_msgs.items():
                    self._arm_pubs[arm].publish(msg)
                self._gripper_pub.publish(gripper_msg)
            deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
            for stamp in stamps:
                if not waiters[stamp].done.wait(max(0.0, deadline - time.monotonic())):
                    missing = [s for s in stamps if not waiters[s].done.is_set()]
                    waited = self.timeout_s if timeout_s is None else timeout_s
                    stripless = [s for s in missing if waiters[s].status is not None]
                    hint = (f"; {len(stripless)} of them were served but no filmstrip arrived: "
                            "is the node's publish_filmstrip false?" if stripless else "")
                    raise PredictorTimeoutError(f"no rollout for plans {missing} within "
                                                f"{waited} s{hint}")
            rollouts: dict[int, Rollout] = {}
            dropped: PlanDroppedError | None = None
            for index, stamp in enumerate(stamps):
                try:
                    rollouts[index] = self._rollout(stamp, waiters[stamp])
                except PlanDroppedError as error:
                    if dropped is None:
                        error.index, dropped = index, error
            if dropped is not None:
                dropped.served = rollouts
                raise dropped
            return [rollouts[index] for index in range(len(stamps))]
        finally:
            with self._lock:
                for stamp in stamps:
                    self._waiters.pop(stamp, None)

    # -- internals -------------------------------------------------------------------------

    def _resolve(self, name: str) -> str:
        namespace = self._node.get_namespace().rstrip("/")
        return f"{namespace}/{name}"

    def _stamps(self, plans: Sequence[PlanRequest]) -> list[int]:
        """Each plan's stamp, moved on by 1 ns past every stamp this client sent (the last
        :data:`STAMP_MEMORY`), so no two plans it sends share one."""
        now = self._node.get_clock().now().nanoseconds
        stamps: list[int] = []
        with self._lock:
            for plan in plans:
                stamp = now if plan.stamp_ns is None else int(plan.stamp_ns)
                while stamp in self._sent:
                    stamp += 1
                self._sent[stamp] = None
                stamps.append(stamp)
            while len(self._sent) > STAMP_MEMORY:
                self._sent.popitem(last=False)
        return stamps

    @staticmethod
    def _messages(stamp: int, plan: PlanRequest, period_s: float
                  ) -> tuple[dict[str, PoseArray], JointTrajectory]:
        """The plan's messages: one PoseArray per arm and the grippers' JointTrajectory."""
        arms = [a for a in ARM_NAMES if a in plan.poses]
        try:
            arm_msgs = {arm: matrices_to_posearray(
                np.asarray(plan.poses[arm], dtype=np.float64),
                header=make_header(stamp, plan.frame_id, "rclpy"), flavour="rclpy")
                for arm in arms}
            positions = np.stack([np.asarray(plan.grippers[a], dtype=np.float64) for a in arms], 1)
            times = np.arange(plan.horizon) * period_s
            gripper_msg = arrays_to_jointtrajectory(
                arms, positions, times, stamp_ns=stamp, frame_id=plan.frame_id, flavour="rclpy")
        except AdapterError as error:  # e.g. a pose that is not a rigid transform
            raise PredictorError(f"plan {stamp}: {error}") from None
        return arm_msgs, gripper_msg

    def _period(self, plan: PlanRequest) -> float:
        if plan.period_s is not None:
            return plan.period_s
        info = self.info
        if info is None:
            raise PredictorError("PlanRequest.period_s is None (the predictor's period) but no "
                                 f"{self._resolve('prediction/info')} has arrived: call "
                                 "wait_for_predictor() first, or give period_s")
        return float(info["plan_period_s"])

    def _on_info(self, msg: String) -> None:
        try:
            info = json.loads(msg.data)
            float(info["plan_period_s"])
        except (ValueError, TypeError, KeyError) as error:
            self._node.get_logger().warning(f"ignoring a malformed prediction/info ({error})")
            return
        with self._lock:
            self._info = info

    def _on_strip(self, msg: Image) -> None:
        stamp = output.stamp_ns_of(msg)
        with self._lock:
            waiter = self._waiters.get(stamp)
            if waiter is None:
                return
            waiter.strip = msg
            self._check(waiter)

    def _on_status(self, msg: DiagnosticStatus) -> None:
        values = output.status_values(msg)
        try:
            stamp = int(values.get("plan_stamp_ns", ""))
        except ValueError:
            return
        with self._lock:
            waiter = self._waiters.get(stamp)
            if waiter is None:
                return
            waiter.status = msg
            self._check(waiter)

    @staticmethod
    def _check(waiter: _Waiter) -> None:
        if waiter.status is None:
            return
        if waiter.status.message != "complete" or waiter.strip is not None:
            waiter.done.set()

    def _rollout(self, stamp: int, waiter: _Waiter) -> Rollout:
        status = waiter.status
        if status is None or waiter.strip is None or status.message != "complete":
            values = output.status_values(status) if status is not None else {}
            raise PlanDroppedError(stamp, values.get("reason", "unknown"), values.get("detail", ""))
        values = output.status_values(status)
        try:
            count = int(values["frames"])
            frames = np.array(output.filmstrip_frames(waiter.strip, count))
            period = int(values["period_ns"])
        except (KeyError, ValueError) as error:  # a node of another version, or another client's
            raise PlanDroppedError(stamp, "bad_output", f"its completion notice and filmstrip "
                                   f"do not fit together ({type(error).__name__}: {error})") from None
        return Rollout(plan_stamp_ns=stamp, frames=frames,
                       stamps_ns=[stamp + k * period for k in range(count)],
                       frame_id=str(waiter.strip.header.frame_id), info=values)


def closest_to_goal(rollouts: Sequence[Rollout], goal: npt.NDArray[np.uint8]) -> int:
    """Index of the rollout whose final frame is closest (RMS) to ``goal`` (resized to fit)."""
    from dreamx_phi_ros.predictor.convert import fit_frame
    from dreamx_phi_ros.scoring.metrics import goal_distance

    if not rollouts:
        raise PredictorError("closest_to_goal: no rollouts to choose from")
    size = rollouts[0].frames.shape[1:3]
    target = fit_frame(np.asarray(goal, dtype=np.uint8), (int(size[0]), int(size[1])))
    distances = [goal_distance(r.frames[-1], target) for r in rollouts]
    return int(np.argmin(distances))
