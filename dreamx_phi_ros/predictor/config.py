"""The predictor node's configuration: one frozen dataclass, and the parameter table it comes from.

:data:`PARAMETERS` is the single source of every ROS parameter's name, default, range and
description; the node declares them from it and builds a :class:`NodeConfig` from their values, so
``config/predictor.yaml``, the descriptors and the validation cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.predictor.api import ARM_NAMES

QosName = Literal["sensor_data", "reliable", "best_effort"]
QOS_NAMES: tuple[str, ...] = ("sensor_data", "reliable", "best_effort")
DTYPES: tuple[str, ...] = ("float32", "bfloat16", "float16")
TRANSPORTS: tuple[str, ...] = ("raw", "compressed")


class ConfigError(DreamXError):
    """A parameter value the node cannot run with."""


@dataclass(frozen=True, slots=True)
class ParameterSpec:
    """One ROS parameter: default, inclusive numeric range or allowed strings, description."""

    name: str
    default: str | int | float | bool | list[str]
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()

    @property
    def is_float(self) -> bool:
        """A float parameter also takes an integer (``plan_period: 1`` is 1.0)."""
        return isinstance(self.default, float)


PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("checkpoint", "", "model checkpoint folder (config.json + *.safetensors); "
                  "empty: the package's default model"),
    ParameterSpec("device", "cpu", "torch device of the model, e.g. cpu or cuda:0"),
    ParameterSpec("dtype", "float32", "model dtype", choices=DTYPES),
    ParameterSpec("threads", 1, "PyTorch CPU threads for the model; 0 = PyTorch's default (one "
                  "per core), faster on an idle CPU, far slower on one that other processes "
                  "share (docs/node.md)", 0, 256),
    ParameterSpec("switch_interval_ms", 0.25, "the Python interpreter's thread switch interval "
                  "(sys.setswitchinterval), process-wide: how long a thread waits at most for "
                  "another to yield; shorter hands a complete plan to the model thread sooner "
                  "(docs/budgets.md); 0 leaves the interpreter's (5 ms by default)", 0.0, 100.0),
    ParameterSpec("decoder", "full", "decoder of the predicted frames: full (the VAE's) or tiny "
                  "(the checkpoint's tiny_decoder/, faster, a little less exact; docs/node.md)",
                  choices=("full", "tiny")),
    ParameterSpec("steps", 0, "sampler steps per rollout; 0 = the model's default", 0, 1000),
    ParameterSpec("seed", 0, "noise seed of every rollout (same plan, same frames)", 0, 2**31 - 1),
    ParameterSpec("warmup", True, "run one rollout at start so the first plan is served at speed"),
    ParameterSpec("arms", list(ARM_NAMES), "arms whose plan/<arm> PoseArray is part of a plan; "
                  "an arm not listed is identity poses with gripper 0"),
    ParameterSpec("plan_period", 0.0, "seconds between planned poses = between predicted "
                  "frames; 0 = the model's frame period (config.json trained_on.frame_period_s, "
                  "0.1 where it records none)", 0.0, 10.0),
    ParameterSpec("max_horizon", 0, "longest plan served, in poses; 0 = the model's max_frames. "
                  "A longer plan is predicted in chained windows (docs/node.md): about one "
                  "rollout's time per window, and less accurate", 0, 100000),
    ParameterSpec("plan_frame", "world", "required frame_id of plans; empty accepts any one"),
    ParameterSpec("plan_timeout", 0.5, "seconds a partial plan waits for its other parts",
                  1e-3, 60.0),
    ParameterSpec("max_plan_age", 2.0, "a plan that waited longer than this (seconds since its "
                  "last part arrived) when the model is free is dropped as stale", 1e-3, 3600.0),
    ParameterSpec("max_batch", 8, "most queued plans served by one predict_many call", 1, 64),
    ParameterSpec("plan_queue_depth", 32, "most complete plans waiting for the model; beyond, "
                  "the oldest is dropped", 1, 1024),
    ParameterSpec("image_transport", "raw", "camera input: raw (observation/image) or compressed "
                  "(observation/image/compressed)", choices=TRANSPORTS),
    ParameterSpec("observation_memory", 60, "camera images kept by stamp: each plan is predicted "
                  "from the last one at or before its stamp (the time of pose 0, when its "
                  "observation was taken), the newest for a plan newer than all; 1 = always the "
                  "last image received", 1, 1000),
    ParameterSpec("default_instruction", "", "instruction used until one arrives on instruction"),
    ParameterSpec("image_qos", "sensor_data", "QoS of the camera subscription", choices=QOS_NAMES),
    ParameterSpec("image_qos_depth", 1, "history depth of the camera subscription", 1, 1000),
    ParameterSpec("plan_qos", "reliable", "QoS of the plan subscriptions", choices=QOS_NAMES),
    ParameterSpec("plan_qos_depth", 32, "history depth of each plan subscription", 1, 1000),
    ParameterSpec("output_qos", "reliable", "QoS of prediction/image and prediction/filmstrip "
                  "(prediction/rollout, the completion notices, is always reliable)",
                  choices=QOS_NAMES),
    ParameterSpec("output_qos_depth", 64, "history depth of the prediction publishers; per-frame "
                  "subscribers need a depth >= the horizon", 1, 10000),
    ParameterSpec("publish_frames", True, "publish prediction/image, one Image per frame"),
    ParameterSpec("publish_filmstrip", True, "publish prediction/filmstrip, one Image per rollout"),
    ParameterSpec("goal_topic", "", "when set (e.g. goal/image), an Image topic of the goal "
                  "(reliable; subscribed volatile and transient local, so any publisher matches and "
                  "a latched goal also reaches a node started after it; the last goal received "
                  "is kept): each completion notice then carries goal_distance "
                  "(RMS of final frame - goal)"),
    ParameterSpec("diagnostics_period", 1.0, "seconds between /diagnostics messages", 0.05, 3600.0),
    ParameterSpec("warn_period", 5.0, "seconds between two warnings of one kind", 0.0, 3600.0),
)


@dataclass(frozen=True, kw_only=True, slots=True)
class NodeConfig:
    """Validated parameter values of the predictor node (see :data:`PARAMETERS`)."""

    checkpoint: str = ""
    device: str = "cpu"
    dtype: str = "float32"
    threads: int = 1
    switch_interval_ms: float = 0.25
    decoder: str = "full"
    steps: int = 0
    seed: int = 0
    warmup: bool = True
    arms: tuple[str, ...] = ARM_NAMES
    plan_period: float = 0.0
    max_horizon: int = 0
    plan_frame: str = "world"
    plan_timeout: float = 0.5
    max_plan_age: float = 2.0
    max_batch: int = 8
    plan_queue_depth: int = 32
    image_transport: str = "raw"
    observation_memory: int = 60
    default_instruction: str = ""
    image_qos: str = "sensor_data"
    image_qos_depth: int = 1
    plan_qos: str = "reliable"
    plan_qos_depth: int = 32
    output_qos: str = "reliable"
    output_qos_depth: int = 64
    publish_frames: bool = True
    publish_filmstrip: bool = True
    goal_topic: str = ""
    diagnostics_period: float = 1.0
    warn_period: float = 5.0

    def __post_init__(self) -> None:
        for spec in PARAMETERS:
            value = getattr(self, spec.name)
            if spec.is_float:
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ConfigError(f"parameter {spec.name}={value!r}: expected a number, "
                                      f"e.g. {spec.default!r}")
                value = float(value)
                object.__setattr__(self, spec.name, value)  # an integer from YAML -> float
            if spec.choices and value not in spec.choices:
                raise ConfigError(f"parameter {spec.name}={value!r}: expected one of "
                                  f"{list(spec.choices)}")
            if spec.low is not None and spec.high is not None and not (
                spec.low <= value <= spec.high
            ):
                raise ConfigError(f"parameter {spec.name}={value!r}: expected a value in "
                                  f"[{spec.low}, {spec.high}]")
        if not self.arms or len(set(self.arms)) != len(self.arms) or any(
            a not in ARM_NAMES for a in self.arms
        ):
            raise ConfigError(f"parameter arms={list(self.arms)}: expected distinct names from "
                              f"{list(ARM_NAMES)}")
        if 0 < self.plan_period < 1e-3:
            raise ConfigError(f"parameter plan_period={self.plan_period!r}: expected 0 (the "
                              "model's frame period) or at least 0.001 s")
        if self.max_horizon == 1:
            raise ConfigError("parameter max_horizon=1: expected 0 (the model's max_frames) or "
                              "at least 2 poses (pose 0 and one future pose)")
        if not self.device:
            raise ConfigError("parameter device='': expected a torch device such as cpu")

    @classmethod
    def from_values(cls, values: dict[str, object]) -> NodeConfig:
        """Build from parameter values (lists become tuples); unknown names are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"unknown predictor parameters {unknown}; known: {sorted(known)}")
        converted = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return cls(**converted)  # type: ignore[arg-type]
