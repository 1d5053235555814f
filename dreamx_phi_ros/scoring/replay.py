"""Reading what the scorer needs from a rosbag2 bag (MCAP or sqlite3) with ``rosbags``.

From the topic contract: one camera's images (``/observation/CAM/image`` or
``/observation/CAM/image/compressed``), ``/instruction`` and the plans. Plans are read from every
group of ``<prefix>plan/left``, ``<prefix>plan/right``, ``<prefix>plan/gripper`` topics: the
prefix ``/`` is the recorded plan (``recorded``); any other prefix (e.g. ``/candidates/3/``) is a
candidate set named after it (``candidates_3``). Frames are kept resized to the model's size, so
memory grows with the bag's length at about H * W * 3 bytes per camera frame.
"""

from __future__ import annotations

import bisect
import json
import re
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.lerobot.bag import bags_inside, folder_of_bags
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
    GripperPart,
    Plan,
    validate_plan,
)

INDEX_TOPIC = "/candidates/index"
PLAN_TOPIC = re.compile(r"^(?P<prefix>(/[^/]+)*/)plan/(?P<part>left|right|gripper)$")
PLAN_TYPES = {"left": "geometry_msgs/msg/PoseArray", "right": "geometry_msgs/msg/PoseArray",
              "gripper": "trajectory_msgs/msg/JointTrajectory"}


class ReplayError(DreamXError):
    """A bag the scorer cannot use."""


@dataclass(frozen=True, slots=True)
class Candidate:
    """A named plan at an observation time."""

    name: str
    plan: Plan


@dataclass(slots=True)
class Recording:
    """What the scorer read from a bag."""

    camera_topic: str
    stamps_ns: list[int] = field(default_factory=list)
    frames: list[npt.NDArray[np.uint8]] = field(default_factory=list)
    frame_id: str = ""
    instructions: list[tuple[int, str]] = field(default_factory=list)
    plans: dict[int, list[Candidate]] = field(default_factory=dict)
    """plan stamp -> candidates (bag plan groups) at that stamp."""
    plans_logged_ns: dict[int, int] = field(default_factory=dict)
    """plan stamp -> the bag log time of the first plan message of that stamp."""
    refused: list[dict[str, object]] = field(default_factory=list)
    """Plans in the bag that did not validate: group, stamp, reason, detail."""
    futures: dict[str, tuple[list[int], list[npt.NDArray[np.uint8]]]] = field(
        default_factory=dict)
    """group -> (stamps, frames) of the camera recorded while that group's plan ran (the
    simulator's candidate sets: ``<prefix>CAM/image[/compressed]``)."""
    info: dict[str, dict[str, object]] = field(default_factory=dict)
    """group -> the candidate's entry of ``/candidates/index`` (kind, success, ...)."""

    def future_near(self, group: str, stamp: int, tolerance_ns: int
                    ) -> npt.NDArray[np.uint8] | None:
        """The group's own recorded frame near ``stamp``, else the main camera's."""
        if group not in self.futures:
            return self.frame_near(stamp, tolerance_ns)
        stamps, frames = self.futures[group]
        return _nearest(stamps, frames, stamp, tolerance_ns)

    def frame_near(self, stamp: int, tolerance_ns: int) -> npt.NDArray[np.uint8] | None:
        """The camera frame closest to ``stamp`` if it is within ``tolerance_ns``."""
        return _nearest(self.stamps_ns, self.frames, stamp, tolerance_ns)

    def observation_at(self, stamp: int, tolerance_ns: int) -> npt.NDArray[np.uint8] | None:
        """The last camera frame at or before ``stamp`` if it is within ``tolerance_ns``: what a
        robot had seen when it planned (a later frame would show part of the future)."""
        index = bisect.bisect_right(self.stamps_ns, stamp) - 1
        if index < 0 or stamp - self.stamps_ns[index] > tolerance_ns:
            return None
        return self.frames[index]

    def instruction_for_plan(self, stamp: int) -> str:
        """The instruction of the plans stamped ``stamp``: the last one logged at or before they
        were. Log times are compared with log times, since header stamps may run on another
        clock (``ros2 bag record`` logs wall time while a graph on simulation time stamps)."""
        return self.instruction_at(self.plans_logged_ns.get(stamp, stamp))

    def instruction_at(self, stamp: int) -> str:
        """The last instruction logged at or before ``stamp`` (else the first one, else '')."""
        before = [text for t, text in self.instructions if t <= stamp]
        if before:
            return before[-1]
        return self.instructions[0][1] if self.instructions else ""


def _nearest(stamps: list[int], frames: list[npt.NDArray[np.uint8]], stamp: int,
             tolerance_ns: int) -> npt.NDArray[np.uint8] | None:
    index = bisect.bisect_left(stamps, stamp)
    best: int | None = None
    for i in (index - 1, index):
        if 0 <= i < len(stamps) and abs(stamps[i] - stamp) <= tolerance_ns and (
            best is None or abs(stamps[i] - stamp) < abs(stamps[best] - stamp)
        ):
            best = i
    return None if best is None else frames[best]


def group_name(prefix: str) -> str:
    """``/`` -> ``recorded``; ``/candidates/3/`` -> ``candidates_3``."""
    return "recorded" if prefix == "/" else prefix.strip("/").replace("/", "_")


def read_recording(
    path: Path, *, camera: str, image_size: tuple[int, int], max_frames: int,
    arms: tuple[str, ...] = ("left", "right"), frame_id: str = "world",
) -> Recording:
    """Read one camera, the instructions and every plan group of the bag at ``path``."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise ReplayError(f"bag {path} does not exist")
    inside = bags_inside(path)
    if inside:
        raise ReplayError(f"{folder_of_bags(path, inside)}: score one bag, e.g. "
                          f"{path / inside[0]}")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as error:  # rosbags raises several unrelated types for unreadable bags
        raise ReplayError(f"bag {path} cannot be opened: {error}") from error
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        raw, compressed = f"/observation/{camera}/image", f"/observation/{camera}/image/compressed"
        camera_topic = compressed if compressed in topics else raw
        groups: dict[str, set[str]] = defaultdict(set)
        for topic in topics:
            match = PLAN_TOPIC.match(topic)
            if match:
                groups[match["prefix"]].add(match["part"])
        needed = {*arms, "gripper"}
        complete = sorted(p for p, parts in groups.items() if needed <= parts)
        names: dict[str, str] = {}
        for prefix in complete:  # `/a/b/` and `/a_b/` would share a report name and a topic
            other = names.setdefault(group_name(prefix), prefix)
            if other != prefix:
                raise ReplayError(f"bag {path}: plan groups {other} and {prefix} would both be "
                                  f"named {group_name(prefix)!r} in the report; rename one")
        if camera_topic not in topics or not complete:
            cameras = sorted({t.split("/")[2] for t in topics if t.startswith("/observation/")
                              and t.split("/")[3:4] == ["image"]})
            missing, remedies = [], []
            if camera_topic not in topics:
                missing.append(f"{raw} (or {compressed})")
                remedies.append(f"choose --camera among {cameras}" if cameras else
                                "record a camera's images")
            if not complete:
                missing.append(f"/plan/{{{','.join(sorted(needed))}}}")
                remedies.append("record the plans too (/plan/left, /plan/right and "
                                "/plan/gripper, or a candidate set's /candidates/cNN/plan/*): "
                                "their stamps are the observation times")
            raise ReplayError(
                f"bag {path} lacks {' and '.join(missing)}; it has cameras {cameras} and topics "
                f"{sorted(topics)}. To score it, {'; and '.join(remedies)}"
            )
        future_topics: dict[str, str] = {}
        for prefix in complete:
            for suffix in (f"{camera}/image/compressed", f"{camera}/image"):
                if prefix != "/" and f"{prefix}{suffix}" in topics:
                    future_topics[f"{prefix}{suffix}"] = group_name(prefix)
                    break
        wanted = {camera_topic, "/instruction", INDEX_TOPIC, *future_topics} | {
            f"{p}plan/{part}" for p in complete for part in needed
        }
        connections = [c for c in reader.connections if c.topic in wanted]
        for c in connections:  # a topic of another type would fail deep inside a decoder
            expected = _expected_type(c.topic)
            if c.msgtype != expected:
                raise ReplayError(f"bag {path}: {c.topic} carries {c.msgtype}; expected "
                                  f"{expected} (the topic contract, docs/score.md)")
        recording = Recording(camera_topic=camera_topic)
        parts: dict[tuple[str, int], dict[str, Any]] = defaultdict(dict)
        repeated: dict[tuple[str, int], str] = {}  # plan -> a topic with two of its parts
        total = sum(c.msgcount for c in connections)
        messages = _checked(reader.messages(connections=connections), path)
        for connection, log_ns, data in tqdm(messages, total=total, desc=f"reading {path.name}",
                                             unit="msg", leave=False):
            try:
                msg: Any = reader.deserialize(data, connection.msgtype)
            except Exception as error:  # rosbags' decoders raise several unrelated types
                raise ReplayError(f"bag {path}: a {connection.topic} message at {log_ns} ns "
                                  f"cannot be decoded: {error}") from error
            topic = connection.topic
            if topic == camera_topic or topic in future_topics:
                decode = compressed_to_rgb if topic.endswith("compressed") else image_to_rgb
                try:
                    frame = fit_frame(decode(msg), image_size)
                except InputError as error:
                    raise ReplayError(f"bag {path}: {topic} at {log_ns} ns: {error}") from error
                if topic in future_topics:
                    stamps, frames = recording.futures.setdefault(future_topics[topic], ([], []))
                    stamps.append(stamp_ns(msg.header.stamp))
                    frames.append(frame)
                    continue
                recording.stamps_ns.append(stamp_ns(msg.header.stamp))
                recording.frames.append(frame)
                recording.frame_id = str(msg.header.frame_id)
            elif topic == INDEX_TOPIC:
                recording.info.update(_index_entries(str(msg.data)))
            elif topic == "/instruction":
                recording.instructions.append((log_ns, str(msg.data)))
            else:
                match = PLAN_TOPIC.match(topic)
                if match:
                    stamp = stamp_ns(msg.header.stamp)
                    found = parts[(match["prefix"], stamp)]
                    if match["part"] in found:
                        repeated.setdefault((match["prefix"], stamp), topic)
                    found[match["part"]] = msg
                    recording.plans_logged_ns.setdefault(stamp, log_ns)  # messages in log order
    finally:
        reader.close()
    for group, (stamps, frames) in list(recording.futures.items()):
        by_time = np.argsort(stamps, kind="stable")
        recording.futures[group] = ([stamps[i] for i in by_time], [frames[i] for i in by_time])
    order = np.argsort(recording.stamps_ns, kind="stable")
    recording.stamps_ns = [recording.stamps_ns[i] for i in order]
    recording.frames = [recording.frames[i] for i in order]
    for (prefix, stamp), found in sorted(parts.items(), key=lambda item: item[0][1]):
        name = group_name(prefix)
        try:
            if (prefix, stamp) in repeated:  # as the node: never a plan from pieces of two
                raise InputError("duplicate_part", f"plan {stamp}: {repeated[prefix, stamp]} has "
                                 "two messages with this stamp; expected one part per topic for "
                                 "each stamp (give each plan its own header.stamp)")
            plan = _plan(found, stamp, arms=arms, max_frames=max_frames, frame_id=frame_id)
        except InputError as error:
            recording.refused.append({"group": name, "stamp_ns": stamp, "reason": error.reason,
                                      "detail": str(error)})
            continue
        recording.plans.setdefault(stamp, []).append(Candidate(name=name, plan=plan))
    return recording


def _expected_type(topic: str) -> str:
    """The message type the scorer reads ``topic`` as (one of the topics it selects)."""
    if topic.endswith("/image/compressed"):
        return "sensor_msgs/msg/CompressedImage"
    if topic.endswith("/image"):
        return "sensor_msgs/msg/Image"
    match = PLAN_TOPIC.match(topic)
    return PLAN_TYPES[match["part"]] if match else "std_msgs/msg/String"


def _checked(messages: Iterator[tuple[Any, int, bytes]], path: Path
             ) -> Iterator[tuple[Any, int, bytes]]:
    """The bag's messages; a storage error (a truncated MCAP, a damaged sqlite3 file) becomes a
    `ReplayError` naming the bag rather than a traceback from inside rosbags."""
    try:
        yield from messages
    except Exception as error:  # rosbags' storage plugins raise several unrelated types
        raise ReplayError(f"bag {path}: reading its messages failed ({type(error).__name__}: "
                          f"{error}); is it truncated or damaged?") from error


def _index_entries(text: str) -> dict[str, dict[str, object]]:
    """The simulator's candidate index (JSON) -> group name -> entry; unreadable -> nothing."""
    try:
        document = json.loads(text)
        entries = document["candidates"]
        return {f"candidates_{e['id']}": dict(e) for e in entries if isinstance(e, dict)}
    except (ValueError, KeyError, TypeError):
        return {}


def _plan(found: dict[str, Any], stamp: int, *, arms: tuple[str, ...], max_frames: int,
          frame_id: str) -> Plan:
    missing = sorted({*arms, "gripper"} - set(found))
    if missing:
        raise InputError("partial", f"plan {stamp} lacks its {missing} parts in the bag")
    names, positions, times = trajectory_to_arrays(found["gripper"], where=f"plan {stamp}")
    period_s = float(times[1] - times[0]) if len(times) > 1 else 0.0
    if period_s <= 0:
        raise InputError("bad_period", f"plan {stamp}: cannot derive a period from "
                         f"time_from_start {times.tolist()}")
    config = AssemblyConfig(arms=arms, period_s=period_s, max_frames=max_frames,
                            frame_id=frame_id)
    # The scorer predicts the first max_frames poses (its horizon) of a longer plan rather than
    # refusing it.
    arm_parts = {arm: ArmPart(frame_id=str(found[arm].header.frame_id),
                              poses=posearray_to_poses(found[arm], where=f"plan/{arm} {stamp}")
                              [:max_frames])
                 for arm in arms}
    gripper = GripperPart(names=tuple(names), positions=positions[:max_frames],
                          times_s=times[:max_frames])
    return validate_plan(config, stamp, arm_parts, gripper, received_s=0.0)
