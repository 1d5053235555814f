"""How far does each camera turn and move within the recorded episodes? Fixed cameras: 0.

    python -m bench.camera_motion BAG [BAG ...] [--window 1.6]

Reads every ``/observation/CAM/pose`` topic (docs/sim.md) of the bags and prints, per bag and
camera, the largest rotation (degrees) and displacement (metres) from the first pose, and the
largest rotation within any span of ``--window`` seconds (1.6 s: one 17-frame model window at
10 Hz). A world model conditioned on the arms' poses alone (eq. 1-2) sees a camera that turns
with an arm as motion of the whole image, which the plan must then explain.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np


def rotation_deg(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Angles (degrees) between unit quaternions ``q`` (N, 4) and ``r`` (4,) or (N, 4)."""
    cos = np.clip(np.abs(np.sum(q * r, axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(cos))


def read_poses(bag: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Camera -> (stamps s, positions (N, 3), quaternions xyzw (N, 4)) from a bag's pose topics."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    rows: dict[str, list[tuple[float, float, float, float, float, float, float, float]]]
    rows = defaultdict(list)
    # as dreamx_phi_ros.scoring.replay: bags without message definitions read as Jazzy's
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections
                 if c.topic.startswith("/observation/") and c.topic.endswith("/pose")]
        for conn, stamp, raw in reader.messages(connections=conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)  # geometry_msgs/PoseStamped
            p, o = msg.pose.position, msg.pose.orientation
            rows[conn.topic.split("/")[2]].append(
                (stamp * 1e-9, p.x, p.y, p.z, o.x, o.y, o.z, o.w))
    out = {}
    for cam, values in rows.items():
        a = np.asarray(sorted(values))
        out[cam] = (a[:, 0], a[:, 1:4], a[:, 4:8])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bags", type=Path, nargs="+", help="rosbag2 folders")
    parser.add_argument("--window", type=float, default=1.6,
                        help="seconds of the span for the within-window figure (default 1.6)")
    args = parser.parse_args(argv)
    if not args.window > 0:
        parser.error(f"--window must be positive, got {args.window}")
    for bag in args.bags:  # all of them before the first is read
        if not (bag / "metadata.yaml").is_file():
            parser.error(f"{bag} is not a rosbag2 folder (no metadata.yaml)")
    totals: dict[str, list[float]] = defaultdict(list)
    windows: dict[str, list[float]] = defaultdict(list)
    print(f"{'bag':48s} {'camera':12s} {'turn':>7s} {'move':>7s} {'in window':>10s}")
    for bag in args.bags:
        poses = read_poses(bag)
        if not poses:
            parser.error(f"{bag} has no /observation/CAM/pose topic")
        for cam, (t, pos, quat) in sorted(poses.items()):
            turn = float(rotation_deg(quat, quat[0]).max())
            move = float(np.linalg.norm(pos - pos[0], axis=1).max())
            window = 0.0
            for i in range(len(t)):
                inside = (t >= t[i]) & (t <= t[i] + args.window + 1e-9)
                window = max(window, float(rotation_deg(quat[inside], quat[i]).max()))
            totals[cam].append(turn)
            windows[cam].append(window)
            print(f"{bag.name[:48]:48s} {cam:12s} {turn:6.1f}° {move:6.3f}m {window:9.1f}°")
    for cam, values in sorted(totals.items()):
        print(f"{cam}: turns {min(values):.1f}-{max(values):.1f}° (mean {np.mean(values):.1f}°) "
              f"over {len(values)} bag(s), up to {max(windows[cam]):.1f}° within "
              f"{args.window:g} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
