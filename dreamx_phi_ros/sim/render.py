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
    """Renders the configured cameras of a :class:`World`; a context manager (frees GL).

    Per camera and instant the scene is updated once and drawn at most twice: a colour pass for
    RGB, and a segmentation pass (flat id colours) whose colour buffer gives the mask and whose
    depth buffer gives the depth. Depth is converted to metres exactly as
    ``mujoco.Renderer`` does in its depth mode (which also draws with segmentation flags), so
    the figures match it while one of its three passes is saved.
    """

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
        h, w = config.height, config.width
        try:
            self._gl = mujoco.GLContext(w, h)
            self._gl.make_current()
            self._context: mujoco.MjrContext | None = mujoco.MjrContext(
                model, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as error:  # GL context errors come as various types
            raise SimError(
                f"cannot create a {w}x{h} MuJoCo offscreen context: {error}; on a machine "
                "without a display set MUJOCO_GL=egl (or osmesa)"
            ) from error
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, w, h)
        self._rgb = np.empty((h, w, 3), dtype=np.uint8)
        self._seg = np.empty((h, w, 3), dtype=np.uint8)
        self._depth = np.empty((h, w), dtype=np.float32)
        self._geom_set = world.scene.object_geoms
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        # Depth buffer -> metres: the reverse-z projection of glFrustum, in float32 as OpenGL.
        extent = model.stat.extent
        znear = np.float32(model.vis.map.znear * extent)
        zfar = np.float32(model.vis.map.zfar * extent)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        self._c = float(np.float32(-0.5) * c - np.float32(0.5))
        self._d = float(np.float32(-0.5) * d)

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
            self._gl.free()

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
        if self._context is None:
            raise SimError("the renderer is closed")
        model, scene = self.world.model, self._scene
        self._gl.make_current()
        self._camera.fixedcamid = model.camera(name).id
        mujoco.mjv_updateScene(model, self.world.data, self._option, None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, scene)
        mujoco.mjr_render(self._rect, scene, self._context)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._context)
        rgb = np.flipud(self._rgb).copy()  # OpenGL rows run bottom-up
        depth_mm = mask = None
        if self.config.depth or self.config.mask:
            scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
            scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
            try:
                mujoco.mjr_render(self._rect, scene, self._context)
            finally:
                scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = False
                scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
            mujoco.mjr_readPixels(self._seg, self._depth, self._rect, self._context)
            if self.config.depth:
                metres = (self._d / (self._depth.astype(np.float64) + self._c)).astype(np.float32)
                metres = np.flipud(metres)
                valid = np.isfinite(metres) & (metres > 0) & (metres < DEPTH_MAX_M)
                depth_mm = np.where(valid, np.rint(metres * 1000.0), 0).astype(np.uint16)
            if self.config.mask:
                mask = self._mask(np.flipud(self._seg))
        return Frame(rgb=rgb, depth_mm=depth_mm, mask=mask)

    def _mask(self, seg: np.ndarray) -> np.ndarray:
        """255 where the id colour belongs to a geom of a manipulated object."""
        ids = seg[..., 0].astype(np.int32) | (seg[..., 1].astype(np.int32) << 8) | (
            seg[..., 2].astype(np.int32) << 16)  # segid + 1, 0 = background
        scene = self._scene
        hit = np.zeros(scene.ngeom + 2, dtype=bool)
        geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.segid >= 0 and g.objtype == geom_type and g.objid in self._geom_set:
                hit[g.segid + 1] = True
        return np.where(hit[np.clip(ids, 0, scene.ngeom + 1)], 255, 0).astype(np.uint8)
