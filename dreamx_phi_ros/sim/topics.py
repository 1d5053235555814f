"""The topic contract: which messages one recorded :class:`Step` becomes, under which names.

Names are relative (``observation/top/image/compressed``); bags prefix ``/``, a node publishes
them relative to its namespace. Per camera CAM:

- ``observation/CAM/image/compressed`` (CompressedImage jpeg) or ``observation/CAM/image``
  (Image rgb8);
- ``observation/CAM/depth/compressed`` (CompressedImage "16UC1; png compressed", millimetres)
  or ``observation/CAM/depth`` (Image 16UC1);
- ``observation/CAM/mask`` (Image mono8, 255 = manipulated object);
- ``observation/CAM/camera_info`` (CameraInfo);
- ``observation/CAM/pose`` (PoseStamped, the optical frame in ``world``);

and ``observation/left_ee``, ``observation/right_ee`` (PoseStamped), ``observation/grippers``
(JointState [left, right], opening in [0, 1]), ``instruction`` (String), ``plan/left``,
``plan/right`` (PoseArray), ``plan/gripper`` (JointTrajectory).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from dreamx_phi_ros.sim import geometry as geo
from dreamx_phi_ros.sim import messages as msgs
from dreamx_phi_ros.sim.config import BagConfig, RenderConfig
from dreamx_phi_ros.sim.episode import Step
from dreamx_phi_ros.sim.messages import Flavour
from dreamx_phi_ros.sim.scene import ARMS

WORLD = "world"
T_COMPRESSED = "sensor_msgs/msg/CompressedImage"
T_IMAGE = "sensor_msgs/msg/Image"
T_INFO = "sensor_msgs/msg/CameraInfo"
T_POSE = "geometry_msgs/msg/PoseStamped"
T_POSES = "geometry_msgs/msg/PoseArray"
T_JOINTS = "sensor_msgs/msg/JointState"
T_TRAJ = "trajectory_msgs/msg/JointTrajectory"
T_STRING = "std_msgs/msg/String"


def optical_frame(camera: str) -> str:
    return f"{camera}_optical"


def observation_topics(render: RenderConfig, bag: BagConfig) -> dict[str, str]:
    """Every topic a step publishes -> its message type, in publishing order."""
    topics: dict[str, str] = {}
    for cam in render.cameras:
        base = f"observation/{cam}"
        if bag.image_transport == "compressed":
            topics[f"{base}/image/compressed"] = T_COMPRESSED
        else:
            topics[f"{base}/image"] = T_IMAGE
        if render.depth:
            if bag.depth_transport == "compressed":
                topics[f"{base}/depth/compressed"] = T_COMPRESSED
            else:
                topics[f"{base}/depth"] = T_IMAGE
        if render.mask:
            topics[f"{base}/mask"] = T_IMAGE
        topics[f"{base}/camera_info"] = T_INFO
        topics[f"{base}/pose"] = T_POSE
    topics["observation/left_ee"] = T_POSE
    topics["observation/right_ee"] = T_POSE
    topics["observation/grippers"] = T_JOINTS
    topics["instruction"] = T_STRING
    topics.update(plan_topics())
    return topics


def plan_topics(prefix: str = "") -> dict[str, str]:
    return {f"{prefix}plan/left": T_POSES, f"{prefix}plan/right": T_POSES,
            f"{prefix}plan/gripper": T_TRAJ}


def plan_messages(poses: np.ndarray, grippers: np.ndarray, stamp_ns: int, period_ns: int,
                  flavour: Flavour, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``plan/left``, ``plan/right`` (PoseArray) and ``plan/gripper`` of (2, N, 4, 4) + (2, N)."""
    for a, arm in enumerate(ARMS):
        yield f"{prefix}plan/{arm}", msgs.pose_array(poses[a], stamp_ns, WORLD, flavour)
    yield f"{prefix}plan/gripper", msgs.joint_trajectory(ARMS, grippers.T, period_ns, stamp_ns,
                                                          flavour)


def camera_messages(step: Step, cam: str, bag: BagConfig, flavour: Flavour,
                    prefix: str = "observation/") -> Iterator[tuple[str, Any]]:
    """Image, depth, mask, camera info and camera pose of one camera."""
    frame, model, stamp = step.frames[cam], step.cameras[cam], step.stamp_ns
    optical = optical_frame(cam)
    base = f"{prefix}{cam}"
    if bag.image_transport == "compressed":
        yield f"{base}/image/compressed", msgs.compressed(
            frame.rgb, stamp, optical, flavour, jpeg_quality=bag.jpeg_quality)
    else:
        yield f"{base}/image", msgs.image(frame.rgb, "rgb8", stamp, optical, flavour)
    if frame.depth_mm is not None:
        if bag.depth_transport == "compressed":
            yield f"{base}/depth/compressed", msgs.compressed(frame.depth_mm, stamp, optical,
                                                              flavour)
        else:
            yield f"{base}/depth", msgs.image(frame.depth_mm, "16UC1", stamp, optical, flavour)
    if frame.mask is not None:
        yield f"{base}/mask", msgs.image(frame.mask, "mono8", stamp, optical, flavour)
    yield f"{base}/camera_info", msgs.camera_info(model.k, model.height, model.width, stamp,
                                                  optical, flavour)
    yield f"{base}/pose", msgs.pose_stamped(model.pos, geo.wxyz_to_xyzw(model.quat_wxyz), stamp,
                                            WORLD, flavour)


def step_messages(step: Step, bag: BagConfig, flavour: Flavour) -> Iterator[tuple[str, Any]]:
    """(relative topic, message) for every message of one recorded step."""
    for cam in step.frames:
        yield from camera_messages(step, cam, bag, flavour)
    for a, arm in enumerate(ARMS):
        yield f"observation/{arm}_ee", msgs.pose_stamped(
            step.tcp_pos[a], step.tcp_quat_xyzw[a], step.stamp_ns, WORLD, flavour)
    yield "observation/grippers", msgs.joint_state(ARMS, step.grippers, step.stamp_ns, flavour)
    yield "instruction", msgs.instruction(step.instruction, flavour)
    yield from plan_messages(step.plan_poses, step.plan_grippers, step.stamp_ns,
                             step.plan_period_ns, flavour)
