"""Success of the scripted tasks, decided from contacts and object poses (never assumed).

Transfer cube: at the end the cube touches a finger of the left gripper and no longer touches the
table (it was handed over and is held up). Insertion: the peg touches the socket's pin (it is
inside the socket) and neither part touches the table. These are the top reward levels of the
gym-aloha tasks, checked on both fingers and on unordered contact pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dreamx_phi_ros.sim.world import World

SOCKET_WALLS = ("socket-1", "socket-2", "socket-3", "socket-4")


def _touches(pairs: set[frozenset[str]], a: str, b: str) -> bool:
    return frozenset((a, b)) in pairs


def _touches_arm(pairs: set[frozenset[str]], geom: str, arm: str) -> bool:
    return any(_touches(pairs, geom, f"vx300s_{arm}/10_{side}_gripper_finger")
               for side in ("left", "right"))


@dataclass(frozen=True, slots=True)
class Outcome:
    """Success flag and the evidence behind it."""

    success: bool
    stage: int
    """0-4, the gym-aloha reward level reached at the end."""
    object_pos: tuple[float, ...]
    """Final position of the (first) manipulated object, world frame."""
    object_quat_xyzw: tuple[float, ...]


def transfer_cube_stage(world: World) -> int:
    pairs = world.contacts()
    left = _touches_arm(pairs, "red_box", "left")
    right = _touches_arm(pairs, "red_box", "right")
    table = _touches(pairs, "red_box", "table")
    stage = 0
    if right:
        stage = 1
    if right and not table:
        stage = 2
    if left:
        stage = 3
    if left and not table:
        stage = 4
    return stage


def insertion_stage(world: World) -> int:
    pairs = world.contacts()
    peg_right = _touches_arm(pairs, "red_peg", "right")
    socket_left = any(_touches_arm(pairs, wall, "left") for wall in SOCKET_WALLS)
    peg_table = _touches(pairs, "red_peg", "table")
    socket_table = any(_touches(pairs, wall, "table") for wall in SOCKET_WALLS)
    peg_socket = any(_touches(pairs, "red_peg", wall) for wall in SOCKET_WALLS)
    stage = 0
    if peg_right and socket_left:
        stage = 1
    if peg_right and socket_left and not peg_table and not socket_table:
        stage = 2
    if peg_socket and not peg_table and not socket_table:
        stage = 3
    if _touches(pairs, "red_peg", "pin") and not peg_table and not socket_table:
        stage = 4
    return stage


def outcome(world: World) -> Outcome:
    """Judge the world's current state (call after the last step)."""
    stage = transfer_cube_stage(world) if world.scene.task == "transfer_cube" else \
        insertion_stage(world)
    pos, quat = world.body_pose(world.scene.object_bodies[0])
    xyzw = np.array([quat[1], quat[2], quat[3], quat[0]])
    return Outcome(success=stage == 4, stage=stage, object_pos=tuple(float(v) for v in pos),
                   object_quat_xyzw=tuple(float(v) for v in xyzw))
