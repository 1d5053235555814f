"""The topic map: which bag topics become which LeRobot features, and how each is synchronised.

The defaults are the project's topic contract (DESIGN.md): cameras ``top`` and ``angle`` with RGB,
optional depth and mask; TCP poses of the arms ``left`` and ``right``; gripper openings; plans; the
instruction. A YAML file given with ``--config`` overrides any part (unknown keys are errors)::

    fps: 30
    on_stale: skip            # skip | split | fill
    cameras:
      top:
        image: {topics: [/observation/top/image/compressed, /observation/top/image]}
        depth: {topics: [/observation/top/depth/compressed], required: false}
    arms:
      left:
        pose: {topics: [/observation/left_ee], policy: linear}
        plan: {topics: [/plan/left], stamp: receive, policy: hold}
    episodes: {split: gap, gap_s: 1.0}
    extras:
      observation.effort: {stream: [/observation/joints], field: effort}
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

import yaml

from dreamx_phi_ros.lerobot.errors import ConfigError

Policy = Literal["hold", "nearest", "linear"]
StampSource = Literal["header", "receive"]


@dataclass(frozen=True, kw_only=True, slots=True)
class StreamConfig:
    """One input stream: the topic it comes from and how it is resampled onto the fps grid."""

    topics: tuple[str, ...]
    """Candidate topic names; the first one the bag has is used (e.g. compressed, then raw)."""
    stamp: StampSource = "header"
    """Which time places a message on the grid: its ``header.stamp`` or the bag's receive time.
    For a plan it decides which plan is in force at a frame (the default map's plans: receive);
    its poses are timed from ``header.stamp`` either way."""
    policy: Policy = "nearest"
    """hold = last message at or before the frame time; nearest; linear (slerp for quaternions)."""
    max_age_s: float | None = None
    """Largest allowed distance between a frame time and the message(s) used; None = 3 / fps."""
    required: bool = True
    """A required stream missing from a bag is an error; an optional one (depth, mask, an extra) is
    exported only when every input bag has it."""

    def __post_init__(self) -> None:
        if not self.topics or not all(isinstance(t, str) and t.startswith("/") for t in self.topics):
            raise ConfigError(f"topics={self.topics!r}: expected a non-empty list of absolute topic names")
        if self.stamp not in get_args(StampSource):
            raise ConfigError(f"stamp={self.stamp!r}: expected one of {get_args(StampSource)}")
        if self.policy not in get_args(Policy):
            raise ConfigError(f"policy={self.policy!r}: expected one of {get_args(Policy)}")
        if self.max_age_s is not None and not self.max_age_s > 0:
            raise ConfigError(f"max_age_s={self.max_age_s!r}: expected a positive number of seconds")

    def max_age(self, fps: int) -> float:
        """The staleness limit in seconds at this fps."""
        return self.max_age_s if self.max_age_s is not None else 3.0 / fps


@dataclass(frozen=True, kw_only=True, slots=True)
class CameraConfig:
    """One camera: RGB (``observation.images.<name>``), optional depth and mask videos."""

    image: StreamConfig
    depth: StreamConfig | None = None
    mask: StreamConfig | None = None

    def __post_init__(self) -> None:
        if self.image.policy == "linear":
            raise ConfigError("image.policy='linear': images are not interpolated; use hold or nearest")
        for name, stream in (("depth", self.depth), ("mask", self.mask)):
            if stream is not None and stream.policy == "linear":
                raise ConfigError(f"{name}.policy='linear': use hold or nearest")


@dataclass(frozen=True, kw_only=True, slots=True)
class ArmConfig:
    """One arm: its TCP pose stream, its plan stream and its joint name in gripper messages."""

    pose: StreamConfig
    plan: StreamConfig | None = None
    gripper_joint: str = ""
    """Name of this arm in ``/observation/grippers`` and ``/plan/gripper``; "" = the arm's name."""


@dataclass(frozen=True, kw_only=True, slots=True)
class ExtraConfig:
    """Any other numeric topic: a message field (dotted path) exported as a float32 vector."""

    stream: StreamConfig
    field: str
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not self.field or not all(part.isidentifier() for part in self.field.split(".")):
            raise ConfigError(f"field={self.field!r}: expected a dotted attribute path like 'effort'")


@dataclass(frozen=True, kw_only=True, slots=True)
class EpisodeConfig:
    """How a bag is cut into episodes."""

    split: Literal["bag", "marker", "gap"] = "bag"
    """bag = one episode per bag; marker = a message on ``marker_topic`` starts a new episode;
    gap = a silence longer than ``gap_s`` on the first camera starts a new episode."""
    marker_topic: str = "/episode_marker"
    gap_s: float = 1.0
    min_frames: int = 2
    """Shorter pieces are reported and skipped."""

    def __post_init__(self) -> None:
        if self.split not in ("bag", "marker", "gap"):
            raise ConfigError(f"split={self.split!r}: expected one of ('bag', 'marker', 'gap')")
        if not self.gap_s > 0:
            raise ConfigError(f"gap_s={self.gap_s!r}: expected a positive number of seconds")
        if self.min_frames < 2:
            raise ConfigError(f"min_frames={self.min_frames!r}: expected an integer >= 2")


def _stream(*topics: str, **kwargs: Any) -> StreamConfig:
    return StreamConfig(topics=tuple(topics), **kwargs)


def _default_cameras() -> dict[str, CameraConfig]:
    return {
        cam: CameraConfig(
            image=_stream(f"/observation/{cam}/image/compressed", f"/observation/{cam}/image"),
            depth=_stream(
                f"/observation/{cam}/depth/compressed", f"/observation/{cam}/depth", required=False
            ),
            mask=_stream(f"/observation/{cam}/mask", required=False),
        )
        for cam in ("top", "angle")
    }


def _default_arms() -> dict[str, ArmConfig]:
    return {
        arm: ArmConfig(
            pose=_stream(f"/observation/{arm}_ee", policy="linear"),
            plan=_stream(f"/plan/{arm}", stamp="receive", policy="hold", required=False),
        )
        for arm in ("left", "right")
    }


@dataclass(frozen=True, kw_only=True, slots=True)
class TopicMap:
    """The whole mapping from a bag to a dataset (see the module docstring for the YAML form)."""

    fps: int = 30
    robot_type: str | None = "bimanual_viperx"
    cameras: dict[str, CameraConfig] = field(default_factory=_default_cameras)
    arms: dict[str, ArmConfig] = field(default_factory=_default_arms)
    grippers: StreamConfig = field(default_factory=lambda: _stream("/observation/grippers", policy="linear"))
    gripper_plan: StreamConfig | None = field(
        default_factory=lambda: _stream("/plan/gripper", stamp="receive", policy="hold", required=False)
    )
    instruction: StreamConfig = field(
        default_factory=lambda: _stream("/instruction", stamp="receive", policy="hold")
    )
    default_task: str | None = None
    """Task text used when the bag has no instruction topic (then the topic is not required)."""
    action_source: Literal["plan", "next_state"] = "plan"
    """plan = the latest plan evaluated one frame ahead (falls back to the next state where no
    plan covers that time, counted in the report); next_state = the state one frame ahead."""
    plan_period_s: float | None = None
    """Spacing of plan poses; None = read from the gripper plan's time_from_start (whose points
    are placed at header.stamp + time_from_start in any case)."""
    depth_max_m: float = 2.0
    """Depth is stored as 8-bit video: 0 = 0 m or no reading, 255 = this distance or farther
    (a 32FC1 +Inf, beyond the sensor's range, included)."""
    on_stale: Literal["skip", "split", "fill"] = "skip"
    """What to do with frames where a required stream is too stale: skip the episode (listed with
    the reason), split around those frames (they are dropped and counted) or fill them with the
    policy's value anyway (counted as stale in the report)."""
    episodes: EpisodeConfig = field(default_factory=EpisodeConfig)
    extras: dict[str, ExtraConfig] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.fps, int) or isinstance(self.fps, bool) or not 1 <= self.fps <= 1000:
            raise ConfigError(f"fps={self.fps!r}: expected an integer frame rate in [1, 1000]")
        if not self.cameras:
            raise ConfigError("cameras={}: expected at least one camera")
        for name in [*self.cameras, *self.arms]:
            if not name.isidentifier():
                raise ConfigError(f"name {name!r}: camera and arm names must be identifiers")
        for key in self.extras:
            if "/" in key or not key or key in _RESERVED:
                raise ConfigError(
                    f"extras key {key!r}: expected a feature name without '/' that is not one of "
                    f"{sorted(_RESERVED)}"
                )
        if self.action_source not in ("plan", "next_state"):
            raise ConfigError(f"action_source={self.action_source!r}: expected one of ('plan', 'next_state')")
        if self.on_stale not in ("skip", "split", "fill"):
            raise ConfigError(f"on_stale={self.on_stale!r}: expected one of ('skip', 'split', 'fill')")
        if self.plan_period_s is not None and not self.plan_period_s > 0:
            raise ConfigError(f"plan_period_s={self.plan_period_s!r}: expected a positive number")
        if not self.depth_max_m > 0:
            raise ConfigError(f"depth_max_m={self.depth_max_m!r}: expected a positive distance")

    def joint(self, arm: str) -> str:
        """The arm's name in gripper messages."""
        return self.arms[arm].gripper_joint or arm

    def with_fps(self, fps: int | None) -> TopicMap:
        """A copy with another fps (the ``--fps`` option); None keeps this one."""
        return self if fps is None else dataclasses.replace(self, fps=fps)


_RESERVED = {
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
    "observation.state",
    "action",
    "task",
}


def load_topic_map(path: Path | None) -> TopicMap:
    """The default topic map, overridden by the YAML file at ``path`` when one is given."""
    if path is None:
        return TopicMap()
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise ConfigError(f"{path}: cannot read the topic map: {error.strerror}") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {error}") from None
    if data is None:
        data = {}
    try:
        return topic_map_from_dict(data)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


def topic_map_from_dict(data: Any) -> TopicMap:
    """Build a TopicMap from plain data (a parsed YAML document); camera/arm maps replace the
    defaults as a whole, the other keys override one by one."""
    return _build(TopicMap, data, "")


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'top level'}: expected a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"{where or 'top level'}: unknown key(s) {unknown}; expected some of {sorted(names)}"
        )
    kwargs = {
        key: _convert(hints[key], value, f"{where}.{key}" if where else key) for key, value in data.items()
    }
    try:
        return cls(**kwargs)
    except ConfigError as error:
        raise ConfigError(f"{where or 'top level'}: {error}") from None
    except TypeError as error:
        raise ConfigError(f"{where or 'top level'}: {error}") from None


def _convert(hint: Any, value: Any, where: str) -> Any:
    origin = get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        options = [a for a in get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _convert(options[0], value, where)
    if dataclasses.is_dataclass(hint):
        if hint is StreamConfig and isinstance(value, (str, list)):
            value = {"topics": value}
        if hint is StreamConfig and isinstance(value, dict) and isinstance(value.get("topics"), str):
            value = {**value, "topics": [value["topics"]]}
        return _build(typing.cast(type, hint), value, where)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        inner = get_args(hint)[1]
        return {str(k): _convert(inner, v, f"{where}.{k}") for k, v in value.items()}
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        return tuple(value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        raise ConfigError(f"{where}={value!r}: expected {hint.__name__}")
    return value
