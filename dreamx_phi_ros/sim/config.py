"""Configuration of the simulator's components, one frozen dataclass each, validated on creation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from dreamx_phi_ros.sim.errors import SimError

Task = Literal["transfer_cube", "insertion"]
Variant = Literal["clean", "randomised"]
Transport = Literal["compressed", "raw"]
Storage = Literal["mcap", "sqlite3"]

TASKS: tuple[Task, ...] = ("transfer_cube", "insertion")
VARIANTS: tuple[Variant, ...] = ("clean", "randomised")
TRANSPORTS: tuple[Transport, ...] = ("compressed", "raw")
STORAGES: tuple[Storage, ...] = ("mcap", "sqlite3")
CAMERAS: tuple[str, ...] = (
    "top", "angle", "angle_close", "left_pillar", "right_pillar", "front_close", "left_wrist",
    "right_wrist",
)
INSTRUCTIONS: dict[str, str] = {
    "transfer_cube": "pick up the red cube with the right arm and hand it over to the left arm",
    "insertion": "pick up the red peg and the blue socket and insert the peg into the socket",
}


def _choice(field: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise SimError(f"{field}={value!r} is not valid; expected one of {list(allowed)}")


def _positive(field: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise SimError(f"{field}={value!r} is not valid; expected a finite number > 0")


@dataclass(frozen=True, kw_only=True, slots=True)
class SceneConfig:
    """Which scene to build and how."""

    task: Task = "transfer_cube"
    """``transfer_cube`` (right arm grasps, hands over to the left) or ``insertion``."""
    variant: Variant = "clean"
    """``clean`` (the shipped look) or ``randomised`` (lighting, colours, textures, distractors)."""
    control_period: float = 0.02
    """Seconds per control step (mocap and gripper command update): 50 Hz as in gym-aloha."""
    episode_duration: float = 8.0
    """Seconds per episode (the scripted policies finish at 8 s)."""

    def __post_init__(self) -> None:
        _choice("task", self.task, TASKS)
        _choice("variant", self.variant, VARIANTS)
        _positive("control_period", self.control_period)
        _positive("episode_duration", self.episode_duration)
        if self.episode_duration < self.control_period:
            raise SimError(
                f"episode_duration={self.episode_duration} is shorter than "
                f"control_period={self.control_period}; expected at least one control step"
            )

    @property
    def steps(self) -> int:
        """Control steps per episode."""
        return round(self.episode_duration / self.control_period)

    @property
    def instruction(self) -> str:
        """The language instruction recorded with every step."""
        return INSTRUCTIONS[self.task]


@dataclass(frozen=True, kw_only=True, slots=True)
class RenderConfig:
    """Cameras and image size."""

    cameras: tuple[str, ...] = ("top", "angle")
    """Scene cameras to render (the cube is ~3 px from ``top`` at 96x128, so ``angle`` too)."""
    height: int = 240
    """Rendered image height in pixels."""
    width: int = 320
    """Rendered image width in pixels."""
    depth: bool = True
    """Render metric depth (uint16 millimetres)."""
    mask: bool = True
    """Render the manipulated objects' segmentation mask (mono8, 255 = object)."""

    def __post_init__(self) -> None:
        if not self.cameras:
            raise SimError("cameras=() is not valid; expected at least one camera name")
        for cam in self.cameras:
            _choice("cameras", cam, CAMERAS)
        if len(set(self.cameras)) != len(self.cameras):
            raise SimError(f"cameras={self.cameras!r} has duplicates; expected distinct names")
        for name, value in (("height", self.height), ("width", self.width)):
            if not isinstance(value, int) or not 16 <= value <= 2048:
                raise SimError(f"{name}={value!r} is not valid; expected an int in [16, 2048]")


@dataclass(frozen=True, kw_only=True, slots=True)
class RecordConfig:
    """What is recorded per step and the plan's sampling."""

    record_every: int = 1
    """Record every N-th control step (1: every step, 50 Hz; 5: 10 Hz, one per model frame)."""
    plan_period: float = 0.1
    """Seconds between planned poses (the model's frame period)."""
    plan_horizon: int = 16
    """Planned steps after the current pose (the plan holds ``plan_horizon + 1`` poses)."""

    def __post_init__(self) -> None:
        if not isinstance(self.record_every, int) or self.record_every < 1:
            raise SimError(f"record_every={self.record_every!r} is not valid; expected an int >= 1")
        _positive("plan_period", self.plan_period)
        if not isinstance(self.plan_horizon, int) or self.plan_horizon < 1:
            raise SimError(f"plan_horizon={self.plan_horizon!r} is not valid; expected an int >= 1")


@dataclass(frozen=True, kw_only=True, slots=True)
class BagConfig:
    """How steps become a rosbag2 bag."""

    storage: Storage = "mcap"
    """rosbag2 storage plugin: ``mcap`` (default) or ``sqlite3``."""
    image_transport: Transport = "compressed"
    """RGB as ``CompressedImage`` jpeg on ``.../image/compressed`` or raw ``Image``."""
    depth_transport: Transport = "compressed"
    """Depth as 16UC1 PNG ``CompressedImage`` on ``.../depth/compressed`` or raw ``Image``."""
    jpeg_quality: int = 90
    """JPEG quality of compressed RGB, 1-100."""
    mcap_compression: Literal["zstd", "none"] = "zstd"
    """MCAP chunk compression (raw masks and depth shrink ~10x); ignored for sqlite3."""

    def __post_init__(self) -> None:
        _choice("storage", self.storage, STORAGES)
        _choice("image_transport", self.image_transport, TRANSPORTS)
        _choice("depth_transport", self.depth_transport, TRANSPORTS)
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            raise SimError(f"jpeg_quality={self.jpeg_quality!r} is not valid; expected 1-100")
        _choice("mcap_compression", self.mcap_compression, ("zstd", "none"))
