"""`ros2 run dreamx_phi_ros predictor`: the world model on a ROS 2 graph (contract: docs/node.md).

A thin rclpy shell: messages are converted by :mod:`.convert`, plans assembled, validated and
queued by :mod:`.core`, outputs built by :mod:`.output`. Threads: the input subscriptions and the
partial-plan timer share one mutually exclusive callback group, the diagnostics timer has a
second, and a :class:`SingleThreadedExecutor` spins them (:func:`make_executor`; rclpy 7.1's
``MultiThreadedExecutor`` delayed a plan by tens of ms: docs/budgets.md). Inference runs in the
node's own model thread, woken through a condition variable when a plan completes, so a slow
rollout never blocks the camera (a guard condition through the executor took 0.7 ms more per
plan).
"""

from __future__ import annotations

import argparse
import difflib
import functools
import json
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import (
    InvalidTopicNameException,
    ParameterException,
    ParameterUninitializedException,
)
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.expand_topic_name import expand_topic_name
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSPolicyKind,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.utilities import remove_ros_args
from rclpy.validate_full_topic_name import validate_full_topic_name
from rclpy.validate_topic_name import validate_topic_name
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from dreamx_phi_ros import shipped
from dreamx_phi_ros.errors import DreamXError, ros_arguments_error
from dreamx_phi_ros.predictor import output
from dreamx_phi_ros.predictor.api import ARM_NAMES, PredictorLike, load_predictor
from dreamx_phi_ros.predictor.chain import chain_windows, predict_chained
from dreamx_phi_ros.predictor.config import PARAMETERS, ConfigError, NodeConfig, ParameterSpec
from dreamx_phi_ros.predictor.convert import (
    InputError,
    compressed_to_rgb,
    fit_frame,
    image_to_rgb,
    posearray_to_poses,
    stamp_ns,
    trajectory_to_arrays,
)
from dreamx_phi_ros.predictor.core import (
    ArmPart,
    AssemblyConfig,
    Counters,
    GripperPart,
    IgnoredPartError,
    LatencyWindow,
    ObservationMemory,
    Plan,
    PlanAssembler,
    PlanQueue,
    RateLimiter,
)
from dreamx_phi_ros.predictor.spinning import stop_executor
from dreamx_phi_ros.scoring import metrics
from dreamx_phi_ros.trained_on import frame_period_for, frame_period_matches, trained_on_of

DIAGNOSTIC_NAME = "dreamx_phi/predictor"


def qos_profile(name: str, depth: int) -> QoSProfile:
    """A QoS parameter value -> profile (``sensor_data`` is best effort, volatile)."""
    if name == "sensor_data":
        profile = QoSProfile(depth=depth)
        profile.reliability = qos_profile_sensor_data.reliability
        profile.durability = qos_profile_sensor_data.durability
        return profile
    reliability = (
        ReliabilityPolicy.RELIABLE if name == "reliable" else ReliabilityPolicy.BEST_EFFORT
    )
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=DurabilityPolicy.VOLATILE)


def instruction_qos() -> QoSProfile:
    """Transient-local, so a node started late still gets the last instruction."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def goal_qos(durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
    """Reliable, depth 1. The node subscribes to the goal twice: volatile (which volatile and
    transient-local publishers both match) and transient-local (which only a transient-local
    publisher matches, and which also receives a goal it latched before the node started)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    text = spec.description + (f" (one of {list(spec.choices)})" if spec.choices else "")
    # Dynamically typed, so `plan_period: 1` in YAML is not refused as an integer: NodeConfig
    # takes it as 1.0 and refuses anything that is not a number.
    descriptor = ParameterDescriptor(description=text, read_only=True,
                                     dynamic_typing=spec.is_float)
    if spec.low is not None and spec.high is not None:
        if isinstance(spec.default, int) and not isinstance(spec.default, bool):
            descriptor.integer_range = [IntegerRange(from_value=int(spec.low),
                                                     to_value=int(spec.high), step=1)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                                  to_value=float(spec.high))]
    if isinstance(spec.default, list):
        descriptor.type = ParameterType.PARAMETER_STRING_ARRAY
    return descriptor


@dataclass(frozen=True, slots=True)
class Observation:
    frame: npt.NDArray[np.uint8]  # model-sized (H, W, 3) RGB
    stamp_ns: int
    frame_id: str


class PredictorNode(Node):
    """Serves ``predictor`` on the topics of docs/node.md.

    ``predictor`` injects a model (tests, the scorer's in-process use); without it the node loads
    the ``checkpoint`` parameter's folder on ``device`` in ``dtype``.
    """

    def __init__(
        self,
        *,
        predictor: PredictorLike | None = None,
        node_name: str = "predictor",
        **node_kwargs: Any,
    ) -> None:
        self._model_thread: threading.Thread | None = None
        super().__init__(node_name, **node_kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        self._warn_unknown_parameters()
        values = {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}
        self.config = NodeConfig.from_values(values)
        cfg = self.config
        if cfg.goal_topic:  # refused before the model loads, in one line, as the other values
            try:
                validate_topic_name(cfg.goal_topic)
                validate_full_topic_name(expand_topic_name(cfg.goal_topic, self.get_name(),
                                                           self.get_namespace()))
            except InvalidTopicNameException as error:
                raise ConfigError(f"parameter goal_topic={cfg.goal_topic!r}: "
                                  f"{str(error).splitlines()[0].rstrip(':')}") from None
        if cfg.switch_interval_ms:
            # Every hand-off between the node's threads (the plan's callback -> the executor ->
            # the model's callback) waits for the GIL; the interpreter's 5 ms made the hand-off's
            # p99 several milliseconds (docs/budgets.md, "The node's overhead").
            sys.setswitchinterval(cfg.switch_interval_ms / 1e3)
        if predictor is None:
            checkpoint = cfg.checkpoint or str(shipped.default_model(
                "pass --ros-args -p checkpoint:=FOLDER (or a --params-file that sets it)"))
            if not cfg.checkpoint:
                self.get_logger().info(f"parameter checkpoint is empty: loading the package's "
                                       f"default model, {checkpoint}")
            predictor = load_predictor(checkpoint, device=cfg.device, dtype=cfg.dtype,
                                       threads=cfg.threads or None, decoder=cfg.decoder)
        self.predictor = predictor
        self.model_name = str(predictor.name)
        self.counters = Counters()
        self.latency = LatencyWindow()
        self.model_time = LatencyWindow()
        self._limiter = RateLimiter(cfg.warn_period)
        self._lock = threading.Lock()
        self.max_horizon = cfg.max_horizon or int(predictor.max_frames)
        # Which view and frame period the weights learnt (a checkpoint's record; test doubles
        # have none): the image topic is the user's remapping, so say it rather than guess.
        trained_on = trained_on_of(predictor)
        self.plan_period = cfg.plan_period or frame_period_for(trained_on)
        """Seconds between planned poses: the parameter, or the model's frame period."""
        if cfg.plan_period and not frame_period_matches(trained_on, cfg.plan_period):
            self.get_logger().warning(
                f"plan_period={cfg.plan_period} s, but {self.model_name} was trained on frames "
                f"{frame_period_for(trained_on)} s apart: its frame k is then not at k * "
                "plan_period; leave plan_period at 0 to take the model's")
        self._assembler = PlanAssembler(AssemblyConfig(
            arms=cfg.arms, period_s=self.plan_period, max_frames=self.max_horizon,
            frame_id=cfg.plan_frame, timeout_s=cfg.plan_timeout,
        ))
        self._queue = PlanQueue(cfg.plan_queue_depth)
        self._observations: ObservationMemory[Observation] = ObservationMemory(
            cfg.observation_memory)
        self._camera_shape: tuple[int, ...] | None = None
        self._instruction: str | None = None
        self._started = time.monotonic()
        self._work = threading.Condition()  # notified when a plan is queued or the node closes
        self._closing = False

        if cfg.warmup:
            self._warm_up()

        input_group = MutuallyExclusiveCallbackGroup()
        diagnostics_group = MutuallyExclusiveCallbackGroup()
        out_qos = qos_profile(cfg.output_qos, cfg.output_qos_depth)
        self._frame_pub = self.create_publisher(Image, "prediction/image", out_qos)
        self._strip_pub = self.create_publisher(Image, "prediction/filmstrip", out_qos)
        # Filled in place for each publish, in the model thread only (output.ImageWriter).
        self._frame_msg, self._strip_msg = output.ImageWriter(), output.ImageWriter()
        self._rollout_pub = self.create_publisher(DiagnosticStatus, "prediction/rollout",
                                                  qos_profile("reliable", cfg.output_qos_depth))
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # What a client needs before its first plan, once, transient local (docs/node.md).
        self._info_pub = self.create_publisher(String, "prediction/info", instruction_qos())
        self._info_pub.publish(String(data=json.dumps(self.info())))

        image_qos = qos_profile(cfg.image_qos, cfg.image_qos_depth)
        if cfg.image_transport == "compressed":
            self.create_subscription(CompressedImage, "observation/image/compressed",
                                     self._on_compressed, image_qos, callback_group=input_group)
        else:
            self.create_subscription(Image, "observation/image", self._on_image, image_qos,
                                     callback_group=input_group)
        self.create_subscription(String, "instruction", self._on_instruction, instruction_qos(),
                                 callback_group=input_group)
        self._goal: npt.NDArray[np.uint8] | None = None
        if cfg.goal_topic:  # the same goal may come on both; the last one received is kept
            # A volatile publisher is incompatible with the transient-local subscription (the
            # volatile one takes it): no "offering incompatible QoS" warning for it.
            quiet = SubscriptionEventCallbacks(incompatible_qos=self._on_volatile_goal_publisher)
            for durability, events in ((DurabilityPolicy.VOLATILE, None),
                                       (DurabilityPolicy.TRANSIENT_LOCAL, quiet)):
                self.create_subscription(Image, cfg.goal_topic, self._on_goal,
                                         goal_qos(durability), callback_group=input_group,
                                         event_callbacks=events)
        plan_qos = qos_profile(cfg.plan_qos, cfg.plan_qos_depth)
        for arm in cfg.arms:
            self.create_subscription(PoseArray, f"plan/{arm}", functools.partial(self._on_arm, arm),
                                     plan_qos, callback_group=input_group)
        self.create_subscription(JointTrajectory, "plan/gripper", self._on_gripper, plan_qos,
                                 callback_group=input_group)
        # On the steady clock, as plan ages are measured: with use_sim_time a node timer follows
        # /clock, and a paused or absent /clock would stop partial plans timing out and the
        # diagnostics that tell why nothing is served.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(min(cfg.plan_timeout / 4, 0.05), self._expire, input_group, clock=steady)
        self.create_timer(cfg.diagnostics_period, self._publish_diagnostics, diagnostics_group,
                          clock=steady)
        self._model_thread = threading.Thread(target=self._serve_forever, name="predictor-model",
                                              daemon=True)
        self._model_thread.start()
        views = list(trained_on.cameras)
        self.get_logger().info(
            f"serving {self.model_name} ({predictor.image_size[0]}x{predictor.image_size[1]}, "
            f"{predictor.max_frames} frames per window, plans up to {self.max_horizon} poses "
            f"{self.plan_period:g} s apart) "
            f"for arms {list(cfg.arms)}, "
            f"{cfg.image_transport} camera"
            + (f"; trained on camera {', '.join(views)}" if views else "")
        )

    def _warn_unknown_parameters(self) -> None:
        """A name given in a params file or by ``-p`` that the node does not declare is not used:
        say so, rather than let a typo (``max_bach``) leave the default without a word."""
        known = [spec.name for spec in PARAMETERS]
        # rclpy's overrides for this node (a private attribute of rclpy 7: none if it moves)
        for name in sorted(getattr(self, "_parameter_overrides", {})):
            if not self.has_parameter(name):
                close = difflib.get_close_matches(name, known, n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                self.get_logger().warning(f"parameter {name} is not a predictor parameter and is "
                                          f"ignored{hint}")

    # -- inputs (input group) --------------------------------------------------------------

    def _on_image(self, msg: Image) -> None:
        self._take_frame(msg, image_to_rgb)

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._take_frame(msg, compressed_to_rgb)

    def _take_frame(self, msg: Any, decode: Any) -> None:
        self.counters.add("images_received")
        try:
            frame = decode(msg)
        except InputError as error:
            self._bad_input(f"image_{error.reason}", str(error))
            return
        if self._camera_shape is not None and frame.shape != self._camera_shape:
            self._bad_input("image_size_changed", f"camera image size changed from "
                            f"{self._camera_shape[1]}x{self._camera_shape[0]} to "
                            f"{frame.shape[1]}x{frame.shape[0]}; using the new size")
        self._camera_shape = frame.shape
        fitted = fit_frame(frame, tuple(self.predictor.image_size))  # type: ignore[arg-type]
        observation = Observation(fitted, stamp_ns(msg.header.stamp), str(msg.header.frame_id))
        self._observations.add(observation.stamp_ns, observation)

    def _on_goal(self, msg: Image) -> None:
        try:
            goal = fit_frame(image_to_rgb(msg), tuple(self.predictor.image_size))  # type: ignore[arg-type]
        except InputError as error:
            self._bad_input(f"goal_{error.reason}", f"goal {error}")
            return
        with self._lock:
            self._goal = goal

    def _on_volatile_goal_publisher(self, info: Any) -> None:
        # Another mismatch (a best-effort publisher) fails the volatile subscription too, which
        # warns about it; only a volatile publisher is expected here.
        if info.last_policy_kind == QoSPolicyKind.DURABILITY:
            self.counters.add("goal_volatile_publishers")

    def _on_instruction(self, msg: String) -> None:
        text = str(msg.data).strip()
        if not text:
            self._bad_input("instruction_empty", "empty instruction ignored; keeping "
                            f"{self._instruction!r}")
            return
        with self._lock:
            self._instruction = text

    def _on_arm(self, arm: str, msg: PoseArray) -> None:
        self.counters.add("plan_parts_received")
        stamp = stamp_ns(msg.header.stamp)
        try:
            self._assembler.admit(stamp, f"plan/{arm}", time.monotonic())
            part = ArmPart(frame_id=str(msg.header.frame_id),
                           poses=posearray_to_poses(msg, where=f"plan/{arm} {stamp}"))
            plan = self._assembler.add_arm(arm, stamp, part, time.monotonic())
        except IgnoredPartError as error:
            self._bad_input(f"ignored_{error.reason}", str(error))
            return
        except InputError as error:
            self._invalid(stamp, error)
            return
        self._enqueue(plan)

    def _on_gripper(self, msg: JointTrajectory) -> None:
        self.counters.add("plan_parts_received")
        stamp = stamp_ns(msg.header.stamp)
        try:
            self._assembler.admit(stamp, "plan/gripper", time.monotonic())
            names, positions, times = trajectory_to_arrays(msg, where=f"plan/gripper {stamp}")
            part = GripperPart(names=tuple(names), positions=positions, times_s=times)
            plan = self._assembler.add_gripper(stamp, part, time.monotonic())
        except IgnoredPartError as error:
            self._bad_input(f"ignored_{error.reason}", str(error))
            return
        except InputError as error:
            self._invalid(stamp, error)
            return
        self._enqueue(plan)

    def _enqueue(self, plan: Plan | None) -> None:
        if plan is None:
            return
        self.counters.add("plans_received")
        dropped = self._queue.push(plan)
        if dropped is not None:
            self._drop(dropped.stamp_ns, "overflow", "plan queue full; dropped the oldest plan")
        with self._work:
            self._work.notify()
        # Let go of the GIL now, so the model thread starts at once rather than after this
        # thread's executor work (up to one switch interval; docs/budgets.md).
        time.sleep(0)

    def _expire(self) -> None:
        for stamp in self._assembler.expire(time.monotonic()):
            self._drop(stamp, "partial", f"plan {stamp} timed out waiting for its other parts")

    # -- inference (the model thread) ------------------------------------------------------

    def _serve_forever(self) -> None:
        while True:
            with self._work:
                while not self._closing and not len(self._queue):
                    self._work.wait()
                if self._closing:
                    return
            try:
                self._serve_queue()
            except Exception as error:  # the model's errors are handled in _run; this is ours
                if not self.context.ok():
                    return  # shutting down: a publisher refused
                self.get_logger().error(f"serving plans failed: {error!r}\n{traceback.format_exc()}")
                self.counters.add("serve_errors")

    def close(self, timeout_s: float = 60.0) -> bool:
        """Stop taking plans and wait for a rollout in progress (``destroy_node`` calls it).

        Returns False if the model thread was still running after ``timeout_s``.
        """
        thread = self._model_thread
        if thread is None:  # __init__ did not get as far as starting it
            return True
        with self._work:
            self._closing = True
            self._work.notify_all()
        if thread is not threading.current_thread():
            thread.join(timeout_s)
        return not thread.is_alive()

    def destroy_node(self) -> None:
        """Stop the model thread before the publishers it uses are destroyed."""
        if not self.close():
            self.get_logger().warning("the model thread is still running a rollout after 60 s; "
                                      "destroying the node without waiting for it")
        super().destroy_node()

    def _serve_queue(self) -> None:
        cfg = self.config
        while not self._closing:
            batch, stale = self._queue.take(time.monotonic(), cfg.max_plan_age, cfg.max_batch)
            for plan in stale:
                self._drop(plan.stamp_ns, "stale", f"plan {plan.stamp_ns} waited more than "
                           f"max_plan_age={cfg.max_plan_age} s")
            if not batch:
                return
            with self._lock:
                instruction = self._instruction
            if instruction is None:
                instruction = cfg.default_instruction
                if not instruction:
                    self._bad_input("instruction_missing", "no instruction yet; predicting with "
                                    "an empty one (set default_instruction)")
            taken = self._observed(batch)
            if taken is not None:
                self._run(*taken, instruction)

    def _observed(self, batch: list[Plan]) -> tuple[list[Plan], Observation] | None:
        """The first plan's observation (the last image at or before its stamp) and the plans
        of the batch that share it. One model call per take: plans of other observations go
        back to the queue, so that their age and a close are checked again before they run.
        Plans with no image at all are dropped."""
        found_each = self._observations.at_each([plan.stamp_ns for plan in batch])
        chosen: Observation | None = None
        plans: list[Plan] = []
        later: list[Plan] = []
        for plan, found in zip(batch, found_each, strict=True):
            if found is None:
                self._drop(plan.stamp_ns, "no_image", "plan arrived before any camera image")
                continue
            observation, kept = found
            if chosen is None:
                chosen = observation
            if observation.stamp_ns != chosen.stamp_ns:
                later.append(plan)
                continue
            plans.append(plan)
            if not kept and self.config.observation_memory > 1:
                self._bad_input("observation_not_kept", f"plan {plan.stamp_ns} is older than "
                                f"every kept camera image (observation_memory="
                                f"{self.config.observation_memory}): is it stamped on another "
                                f"clock than the camera, or did it wait longer than that many "
                                f"images take to arrive (then raise observation_memory)? "
                                f"Predicting from the newest, {observation.stamp_ns}")
        for plan in self._queue.put_back(later):
            self._drop(plan.stamp_ns, "overflow", "plan queue full; dropped the oldest plan")
        return None if chosen is None else (plans, chosen)

    def _run(self, batch: list[Plan], observation: Observation, instruction: str) -> None:
        started = time.monotonic()
        try:
            frames = self._predict(batch, observation.frame, instruction)
        except Exception as error:  # a model failure must not kill the node
            self.get_logger().error(f"model failed on {len(batch)} plan(s): {error!r}")
            for plan in batch:
                self._drop(plan.stamp_ns, "model_error", f"model error: {error}")
            return
        model_s = time.monotonic() - started
        self.model_time.add(model_s)
        self.counters.add("predict_calls")
        for plan, rollout in zip(batch, frames, strict=True):
            try:
                self._serve_rollout(plan, rollout, observation, started_s=started,
                                    model_s=model_s, batch_size=len(batch))
            except Exception as error:  # one plan's failure must not leave the others unanswered
                if not self.context.ok():
                    raise  # shutting down: a publisher refused
                self.get_logger().error(f"serving plan {plan.stamp_ns} failed: {error!r}")
                self.counters.add("serve_errors")
                self._drop(plan.stamp_ns, "serve_error", f"plan {plan.stamp_ns}: publishing its "
                           f"rollout failed: {error!r}")

    def _serve_rollout(self, plan: Plan, rollout: npt.NDArray[np.uint8], observation: Observation,
                       *, started_s: float, model_s: float, batch_size: int) -> None:
        """Publish one plan's frames, filmstrip and completion notice."""
        stamps = plan.frame_stamps_ns()
        if self.config.publish_frames:
            for frame, stamp in zip(rollout, stamps, strict=True):
                self._frame_pub.publish(self._frame_msg.fill(frame, stamp, observation.frame_id))
        if self.config.publish_filmstrip:
            self._strip_pub.publish(
                self._strip_msg.fill_filmstrip(rollout, plan.stamp_ns, observation.frame_id))
        with self._lock:
            goal = self._goal
        extra: dict[str, object] = {}
        if goal is not None:
            extra["goal_distance"] = f"{metrics.goal_distance(rollout[-1], goal):.6f}"
        latency = time.monotonic() - plan.received_s
        self._rollout_pub.publish(output.rollout_status(
            plan.stamp_ns, ok=True, message="complete", model=self.model_name,
            values={
                "frames": plan.horizon, "period_ns": plan.period_ns,
                "windows": len(chain_windows(plan.horizon, int(self.predictor.max_frames))),
                "first_stamp_ns": stamps[0], "last_stamp_ns": stamps[-1],
                "height": rollout.shape[1], "width": rollout.shape[2],
                "frame_id": observation.frame_id,
                "observation_stamp_ns": observation.stamp_ns, "batch_size": batch_size,
                "queue_ms": f"{(started_s - plan.received_s) * 1e3:.3f}",
                "model_ms": f"{model_s * 1e3:.3f}", "latency_ms": f"{latency * 1e3:.3f}",
                **extra,
            },
        ))
        self.latency.add(latency)
        self.counters.add("rollouts_served")

    def _predict(
        self, batch: list[Plan], frame: npt.NDArray[np.uint8], instruction: str
    ) -> npt.NDArray[np.uint8]:
        cfg = self.config
        height, width = self.predictor.image_size
        horizon = batch[0].horizon
        if horizon > self.predictor.max_frames:  # past one window: chain (docs/node.md)
            frames = predict_chained(self.predictor, frame, instruction,
                                     np.stack([p.poses for p in batch]),
                                     np.stack([p.grippers for p in batch]),
                                     seed=cfg.seed, steps=cfg.steps or None)
        elif len(batch) == 1:
            plan = batch[0]
            single = self.predictor.predict(frame, instruction, plan.poses, plan.grippers,
                                            seed=cfg.seed, steps=cfg.steps or None)
            frames = np.asarray(single)[None]
        else:
            poses = np.stack([p.poses for p in batch])
            grippers = np.stack([p.grippers for p in batch])
            frames = np.asarray(self.predictor.predict_many(frame, instruction, poses, grippers,
                                                            seed=cfg.seed, steps=cfg.steps or None))
        expected = (len(batch), horizon, height, width, 3)
        if frames.shape != expected or frames.dtype != np.uint8:
            raise DreamXError(f"model returned {frames.dtype} {frames.shape}, expected uint8 "
                              f"{expected}")
        return frames

    def _warm_up(self) -> None:
        height, width = self.predictor.image_size
        horizon = int(self.predictor.max_frames)
        started = time.monotonic()
        try:
            self.predictor.predict(
                np.full((height, width, 3), 128, np.uint8), self.config.default_instruction,
                np.tile(np.eye(4), (len(ARM_NAMES), horizon, 1, 1)),
                np.zeros((len(ARM_NAMES), horizon)), seed=self.config.seed,
                steps=self.config.steps or None,
            )
        except Exception as error:  # report any model failure as one clear start-up error
            raise DreamXError(f"the warm-up rollout of {self.model_name} failed on "
                              f"{self.config.device}/{self.config.dtype}: {error}") from error
        self.get_logger().info(f"warm-up rollout of {horizon} frames took "
                               f"{time.monotonic() - started:.3f} s")

    # -- bookkeeping -----------------------------------------------------------------------

    def _bad_input(self, counter: str, message: str) -> None:
        self.counters.add(counter)
        held = self._limiter.allow(counter, time.monotonic())
        if held is not None:
            suffix = f" ({held} more like this since the last warning)" if held else ""
            self.get_logger().warning(message + suffix)

    def _invalid(self, stamp: int, error: InputError) -> None:
        self._assembler.reject(stamp, time.monotonic())
        self._drop(stamp, f"invalid_{error.reason}", str(error))

    def _drop(self, stamp: int, reason: str, message: str) -> None:
        self._bad_input(f"dropped_{reason}", message)
        self._rollout_pub.publish(output.rollout_status(
            stamp, ok=False, message=f"dropped: {reason}", model=self.model_name,
            values={"reason": reason, "detail": message},
        ))

    def info(self) -> dict[str, object]:
        """The node's fixed facts, published once on ``prediction/info`` as JSON."""
        return {
            "model": self.model_name,
            "image_size": [int(v) for v in self.predictor.image_size],
            "max_frames": int(self.predictor.max_frames), "max_horizon": self.max_horizon,
            "plan_period_s": self.plan_period, "arms": list(self.config.arms),
            "plan_frame": self.config.plan_frame,
            "trained_on_cameras": list(trained_on_of(self.predictor).cameras),
        }

    def diagnostics_values(self) -> dict[str, object]:
        counts = self.counters.snapshot()
        invalid = sum(v for k, v in counts.items() if k.startswith("dropped_invalid_"))
        values: dict[str, object] = {
            "model": self.model_name,
            "image_size": "x".join(str(v) for v in self.predictor.image_size),
            "max_frames": self.predictor.max_frames, "max_horizon": self.max_horizon,
            "device": self.config.device, "dtype": self.config.dtype,
            "rollouts_served": counts.get("rollouts_served", 0),
            "plans_received": counts.get("plans_received", 0),
            "plans_dropped_stale": counts.get("dropped_stale", 0),
            "plans_dropped_partial": counts.get("dropped_partial", 0),
            "plans_dropped_invalid": invalid,
            "plans_dropped_overflow": counts.get("dropped_overflow", 0),
            "plans_dropped_no_image": counts.get("dropped_no_image", 0),
            "latency_p50_ms": f"{self.latency.percentile(50) * 1e3:.2f}",
            "latency_p99_ms": f"{self.latency.percentile(99) * 1e3:.2f}",
            "model_p50_ms": f"{self.model_time.percentile(50) * 1e3:.2f}",
            "queued_plans": len(self._queue), "partial_plans": self._assembler.pending,
            "uptime_s": f"{time.monotonic() - self._started:.1f}",
        }
        values.update({f"count.{k}": v for k, v in counts.items()})
        return values

    def _publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        waiting = len(self._observations) == 0
        level = DiagnosticStatus.WARN if waiting else DiagnosticStatus.OK
        message = "waiting for a camera image" if waiting else "serving"
        self._diag_pub.publish(output.diagnostics_array(
            self.get_clock().now().nanoseconds, name=f"{DIAGNOSTIC_NAME}: {self.get_name()}",
            level=level, message=message, model=self.model_name, values=values,
        ))


def make_executor(node: Node) -> Executor:
    """The executor ``ros2 run`` spins the node on, with ``node`` added.

    Single-threaded: every callback is short (inference has its own thread), and the pinned
    rclpy's ``MultiThreadedExecutor`` re-yields tasks its pool has not started yet, a busy loop
    that holds the GIL (ros2/rclpy#1452, fixed by #1547 in Rolling): with two threads it added
    p50 44-53 ms, p99 87-113 ms between a planner's publish and the node's rollout, and under a
    30 Hz camera the node took 309-464 of 600 images (docs/budgets.md, "The executor").
    """
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    return executor


def spin(node: Node) -> None:
    """Spin ``node`` on :func:`make_executor` until shutdown (SIGINT/SIGTERM), then clean up."""
    executor = make_executor(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A signal that shuts the context down between the executor's context check and its
        # wait-set creation surfaces as RCLError ("the given context is not valid"): that is the
        # shutdown we asked for. Anything raised while the context is still valid is a real error.
        if node.context.ok():
            raise
    finally:
        stop_executor(executor)
        node.destroy_node()  # a PredictorNode's closes first: one wait for a rollout in flight


def _parser() -> argparse.ArgumentParser:
    lines = [f"  {spec.name} (default {spec.default!r}): {spec.description}"
             + (f"; one of {list(spec.choices)}" if spec.choices else "")
             + (f"; range [{spec.low}, {spec.high}]" if spec.low is not None else "")
             for spec in PARAMETERS]
    return argparse.ArgumentParser(
        prog="predictor",
        description="Serve the DreamX-Phi world model on ROS 2: camera + instruction + plan in, "
                    "predicted images out (docs/node.md). ROS arguments follow --ros-args, e.g. "
                    "--ros-args --params-file config/predictor.yaml -p checkpoint:=DIR",
        epilog="parameters:\n" + "\n".join(lines),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def parameter_error(error: ParameterException) -> str:
    """One line for a parameter value rclpy refused (its message ends with the parameter name)."""
    hint = ""
    if isinstance(error, ParameterUninitializedException):
        hint = ("; an empty list ([]) has no type in ROS 2, so the parameter has no value: give "
                "at least one element, e.g. arms:=[left]")
    return f"bad parameter: {error}{hint}"


def main(argv: Sequence[str] | None = None, *, predictor: PredictorLike | None = None) -> int:
    """Entry point: ``python -m dreamx_phi_ros.predictor.node [--ros-args ...]``.

    rclpy's signal handlers turn SIGINT and SIGTERM into a context shutdown: the executor stops,
    the running rollout (if any) finishes, the node is destroyed and the process exits with 0.
    """
    args = list(sys.argv if argv is None else argv)
    try:
        plain = remove_ros_args(args)
    except rclpy_implementation.RCLError as error:  # no such params file, `-p` without :=
        print(f"predictor: error: {ros_arguments_error(error)}", file=sys.stderr)
        return 2
    _parser().parse_args(plain[1:])  # --help, and refuses unknown options
    rclpy.init(args=args)
    try:
        try:
            node = PredictorNode(predictor=predictor)
        except DreamXError as error:
            print(f"predictor: error: {error}", file=sys.stderr)
            return 2
        except ParameterException as error:  # rclpy refused a value: type, range, empty list
            print(f"predictor: error: {parameter_error(error)}", file=sys.stderr)
            return 2
        spin(node)
        print("predictor: shut down cleanly", file=sys.stderr)
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
