"""The physics state of one scene: reset from a seed, command the arms, step, read poses, contacts.

The tool-centre point (TCP) of an arm is the frame of its mocap body: the weld holds the gripper
link at a fixed pose in that frame (about 13.5 cm behind the point between the fingertips), so the
commanded mocap pose and the measured TCP agree whenever the weld is satisfied. The measured TCP is
the gripper link's pose composed with the inverse of the weld's relative pose.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dreamx_phi_ros.sim import geometry as geo
from dreamx_phi_ros.sim.config import SceneConfig
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.scene import ARMS, Scene

GRIPPER_CLOSED = 0.01844
GRIPPER_RANGE = 0.03956
"""Finger position = GRIPPER_CLOSED + g * GRIPPER_RANGE for an opening g in [0, 1]."""
# Object start ranges (x, y, z) as in gym-aloha's utils.sample_box_pose / sample_insertion_pose.
OBJECT_RANGES: dict[str, tuple[tuple[float, float], tuple[float, float], float]] = {
    "box": ((0.0, 0.2), (0.4, 0.6), 0.05),
    "peg": ((0.1, 0.2), (0.4, 0.6), 0.05),
    "socket": ((-0.2, -0.1), (0.4, 0.6), 0.05),
}
START_ARM_QPOS = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.02239, -0.02239])


class World:
    """MuJoCo model + data with the bimanual end-effector interface."""

    def __init__(self, scene: Scene, config: SceneConfig) -> None:
        self.scene = scene
        self.config = config
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        self.substeps = round(config.control_period / self.model.opt.timestep)
        self.steps_done = 0
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION

    # -- episode ----------------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        """Arms at the start pose, objects at poses drawn from ``seed``, mocap on the TCPs."""
        if not isinstance(seed, int) or seed < 0:
            raise SimError(f"seed={seed!r} is not valid; expected an int >= 0")
        mujoco.mj_resetData(self.model, self.data)
        rng = np.random.default_rng(seed)
        self.data.qpos[0:8] = START_ARM_QPOS
        self.data.qpos[8:16] = START_ARM_QPOS
        for name in self.scene.object_bodies:
            (x0, x1), (y0, y1), z = OBJECT_RANGES[name]
            adr = int(self.model.jnt_qposadr[self.model.body(name).jntadr[0]])
            self.data.qpos[adr:adr + 7] = [rng.uniform(x0, x1), rng.uniform(y0, y1), z, 1, 0, 0, 0]
        mujoco.mj_forward(self.model, self.data)
        for arm in ARMS:
            pos, quat = self.tcp(arm)
            self.command(arm, pos, quat, 0.0)
        mujoco.mj_forward(self.model, self.data)
        self.steps_done = 0

    @property
    def time(self) -> float:
        """Simulation time in seconds since the reset."""
        return float(self.data.time)

    def get_state(self) -> np.ndarray:
        """The full integration state (time, qpos, qvel, act, mocap, ctrl, ...) as one vector."""
        size = mujoco.mj_stateSize(self.model, self._state_spec)
        state = np.empty(size)
        mujoco.mj_getState(self.model, self.data, state, self._state_spec)
        return state

    def set_state(self, state: np.ndarray, steps_done: int) -> None:
        """Restore a state from :meth:`get_state`."""
        size = mujoco.mj_stateSize(self.model, self._state_spec)
        if state.shape != (size,):
            raise SimError(f"state has shape {state.shape}; expected ({size},) for this scene")
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_setState(self.model, self.data, state, self._state_spec)
        mujoco.mj_forward(self.model, self.data)
        self.steps_done = steps_done

    # -- commands ---------------------------------------------------------------------------
    def command(self, arm: str, pos: np.ndarray, quat_wxyz: np.ndarray, opening: float) -> None:
        """Set the arm's TCP target (the mocap pose) and gripper opening in [0, 1]."""
        i = self.scene.mocap_index[arm]
        self.data.mocap_pos[i] = pos
        self.data.mocap_quat[i] = geo.quat_normalise(quat_wxyz)
        finger = GRIPPER_CLOSED + float(np.clip(opening, 0.0, 1.0)) * GRIPPER_RANGE
        first = 0 if arm == "left" else 2
        self.data.ctrl[first:first + 2] = (finger, -finger)  # the two fingers mirror each other

    def step(self) -> None:
        """Advance one control period."""
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self.steps_done += 1
        if not np.all(np.isfinite(self.data.qpos)):
            raise SimError(f"the simulation diverged at t={self.time:.3f} s (non-finite qpos)")

    # -- readings ---------------------------------------------------------------------------
    def tcp(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """Measured TCP pose (position, wxyz quaternion) in the world frame."""
        body = self.scene.gripper_body[arm]
        rel_p, rel_q = self.scene.weld_relpose[arm]
        inv_p, inv_q = geo.inverse(rel_p, rel_q)
        return geo.compose(self.data.xpos[body].copy(), self.data.xquat[body].copy(), inv_p, inv_q)

    def gripper(self, arm: str) -> float:
        """Measured gripper opening in [0, 1]."""
        q = float(self.data.qpos[self.scene.finger_qpos[arm]])
        return float(np.clip((q - GRIPPER_CLOSED) / GRIPPER_RANGE, 0.0, 1.0))

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A body's world pose (position, wxyz)."""
        body = self.model.body(name).id
        return self.data.xpos[body].copy(), self.data.xquat[body].copy()

    def contacts(self) -> set[frozenset[str]]:
        """Unordered geom-name pairs in contact now."""
        pairs: set[frozenset[str]] = set()
        for i in range(self.data.ncon):
            contact = self.data.contact[i]
            pairs.add(frozenset((self.model.geom(contact.geom1).name,
                                 self.model.geom(contact.geom2).name)))
        return pairs
