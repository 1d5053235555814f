"""Headless rendering: RGB, metric depth and the object mask per camera, plus camera models.

Rendering uses MuJoCo's offscreen context (set ``MUJOCO_GL=egl`` on a machine without a display;
it works on a CPU with Mesa). Camera conventions follow ROS/OpenCV: the pose of a camera is its
optical frame in the world (x right, y down, z forward), whereas MuJoCo cameras look along -z with
y up; intrinsics are the pinhole of the camera's vertical field of view with square pixels and
the principal point at the image centre.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from types import TracebackType

import mujoco
import numpy as np

from dreamx_phi_ros.sim import geometry as geo
from dreamx_phi_ros.sim.config import RenderConfig
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.world import World

MJ_TO_OPTICAL = np.diag([1.0, -1.0, -1.0])
"""MuJoCo camera axes (x right, y up, z back) to the optical frame (x right, y down, z forward)."""
DEPTH_MAX_M = 10.0
"""Depth beyond this (the sky, the far plane) is written as 0, the ROS "no reading" value."""


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Pinhole intrinsics and the world pose of one camera's optical frame."""

    name: str
    height: int
    width: int
    k: np.ndarray
    """3x3 intrinsic matrix."""
    pos: np.ndarray
    quat_wxyz: np.ndarray


@dataclass(frozen=True, slots=True)
class Frame:
    """What one camera sees at one instant."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    depth_mm: np.ndarray | None
    """(H, W) uint16 millimetres, 0 = no reading."""
    mask: np.ndarray | None
    """(H, W) uint8, 255 on the manipulated objects."""


def ensure_headless_gl() -> None:
    """Default to EGL when no display is set (MuJoCo reads MUJOCO_GL when it first renders)."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


class SceneRenderer:
    """Renders the configured cameras of a :class:`World`; a context manager (frees GL)."""

    def __init__(self, world: World, config: RenderConfig) -> None:
        ensure_headless_gl()
        self.world = world
        self.config = config
        model = world.model
        names = [model.camera(i).name for i in range(model.ncam)]
        for cam in config.cameras:
            if cam not in names:
                raise SimError(f"camera {cam!r} is not in the scene; expected one of {names}")
        # The offscreen buffer must hold the image.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), config.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), config.height)
        try:
            self._renderer = mujoco.Renderer(model, config.height, config.width)
        except Exception as error:  # GL context errors come as various types
            raise SimError(
                f"cannot create a {config.width}x{config.height} MuJoCo renderer: {error}; on a "
                "machine without a display set MUJOCO_GL=egl (or osmesa)"
            ) from error
        self._object_geoms = np.array(sorted(world.scene.object_geoms), dtype=np.int32)

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def camera(self, name: str) -> CameraModel:
        """The camera's intrinsics and current optical-frame pose in the world."""
        model, data = self.world.model, self.world.data
        cam = model.camera(name).id
        h, w = self.config.height, self.config.width
        f = (h / 2.0) / np.tan(np.deg2rad(float(model.cam_fovy[cam])) / 2.0)
        k = np.array([[f, 0.0, w / 2.0 - 0.5], [0.0, f, h / 2.0 - 0.5], [0.0, 0.0, 1.0]])
        rot = data.cam_xmat[cam].reshape(3, 3) @ MJ_TO_OPTICAL
        return CameraModel(name=name, height=h, width=w, k=k, pos=data.cam_xpos[cam].copy(),
                           quat_wxyz=geo.matrix_to_quat(rot))

    def render(self, name: str) -> Frame:
        """RGB, and depth and mask as configured, of camera ``name`` in the current state."""
        r, data = self._renderer, self.world.data
        r.update_scene(data, camera=name)
        rgb = r.render().copy()
        depth_mm = mask = None
        if self.config.depth:
            r.enable_depth_rendering()
            r.update_scene(data, camera=name)
            depth = r.render()
            r.disable_depth_rendering()
            valid = np.isfinite(depth) & (depth > 0) & (depth < DEPTH_MAX_M)
            depth_mm = np.where(valid, np.rint(depth * 1000.0), 0).astype(np.uint16)
        if self.config.mask:
            r.enable_segmentation_rendering()
            r.update_scene(data, camera=name)
            seg = r.render()
            r.disable_segmentation_rendering()
            hit = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(
                seg[..., 0], self._object_geoms)
            mask = np.where(hit, 255, 0).astype(np.uint8)
        return Frame(rgb=rgb, depth_mm=depth_mm, mask=mask)
