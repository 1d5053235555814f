"""`ros2 run dreamx_phi_ros sim`: the simulator live on a ROS 2 graph (a thin rclpy shell).

Publishes the topic contract (relative names, remappable) of :mod:`dreamx_phi_ros.sim.topics`
from back-to-back scripted episodes, plus ``/clock`` (simulation time) so that nodes run with
``use_sim_time`` follow it. ``instruction`` is transient-local so a late subscriber still gets it.
Parameters (all read once at start-up)::

    task (transfer_cube|insertion), variant (clean|randomised), seed (first seed),
    cameras (string list), height, width, record_every (control steps per tick, default 5 = 10 Hz),
    plan_period, plan_horizon, image_transport, depth_transport (compressed|raw),
    jpeg_quality, rate (simulated seconds per wall second, default 1.0),
    episodes (stop after this many, 0 = forever)

Example: ``ros2 run dreamx_phi_ros sim --ros-args -p task:=insertion -p variant:=randomised``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from typing import Any

from dreamx_phi_ros.sim.config import BagConfig, RecordConfig, RenderConfig, SceneConfig
from dreamx_phi_ros.sim.errors import SimError

PARAMETERS: dict[str, tuple[Any, str]] = {
    "task": ("transfer_cube", "scripted task: transfer_cube or insertion"),
    "variant": ("clean", "scene look: clean or randomised"),
    "seed": (0, "seed of the first episode; each next episode takes the next seed"),
    "cameras": (["top", "angle"], "cameras to render and publish"),
    "height": (240, "image height in pixels"),
    "width": (320, "image width in pixels"),
    "record_every": (5, "50 Hz control steps per published state (5: 10 Hz)"),
    "plan_period": (0.1, "seconds between planned poses"),
    "plan_horizon": (16, "planned steps after the current pose"),
    "image_transport": ("compressed", "compressed (jpeg CompressedImage) or raw (Image)"),
    "depth_transport": ("compressed", "compressed (16UC1 png) or raw (Image 16UC1)"),
    "jpeg_quality": (90, "jpeg quality 1-100"),
    "rate": (1.0, "simulated seconds per wall-clock second"),
    "episodes": (0, "episodes to run before the node exits; 0 runs forever"),
}


def configs_from(values: dict[str, Any]) -> tuple[SceneConfig, RenderConfig, RecordConfig,
                                                   BagConfig]:
    """The simulator configs of a parameter dictionary (validated by the configs)."""
    scene = SceneConfig(task=values["task"], variant=values["variant"])
    render = RenderConfig(cameras=tuple(values["cameras"]), height=int(values["height"]),
                          width=int(values["width"]))
    record = RecordConfig(record_every=int(values["record_every"]),
                          plan_period=float(values["plan_period"]),
                          plan_horizon=int(values["plan_horizon"]))
    bag = BagConfig(image_transport=values["image_transport"],
                    depth_transport=values["depth_transport"],
                    jpeg_quality=int(values["jpeg_quality"]))
    return scene, render, record, bag


def make_node(args: Sequence[str] | None = None) -> Any:
    """Build the node (rclpy must be initialised)."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.clock import Clock as RosClock
    from rclpy.clock import ClockType
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from rosgraph_msgs.msg import Clock

    from dreamx_phi_ros.sim.live import LiveSim
    from dreamx_phi_ros.sim.messages import message_class, time_msg
    from dreamx_phi_ros.sim.render import ensure_headless_gl
    from dreamx_phi_ros.sim.topics import observation_topics

    class SimNode(Node):
        def __init__(self) -> None:
            super().__init__("sim")
            values = {}
            for name, (default, text) in PARAMETERS.items():
                # a float parameter also takes an integer (rate:=2), checked below
                self.declare_parameter(name, default, ParameterDescriptor(
                    description=text, dynamic_typing=isinstance(default, float)))
                values[name] = self.get_parameter(name).value
                if isinstance(default, float) and (isinstance(values[name], bool) or
                                                   not isinstance(values[name], int | float)):
                    raise SimError(f"parameter {name}={values[name]!r} is not valid; expected a "
                                   "number")
            if not float(values["rate"]) > 0 or not math.isfinite(float(values["rate"])):
                raise SimError(f"parameter rate={values['rate']} is not valid; expected > 0")
            if int(values["seed"]) < 0:  # numpy's generators take no negative seed
                raise SimError(f"parameter seed={values['seed']} is not valid; expected >= 0")
            if int(values["episodes"]) < 0:
                raise SimError(f"parameter episodes={values['episodes']} is not valid; expected "
                               "0 (run forever) or more")
            self.episodes = int(values["episodes"])
            scene, render, record, bag = configs_from(values)
            ensure_headless_gl()
            self.sim = LiveSim(scene, render, record, bag, seed=int(values["seed"]))
            latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.pubs = {
                topic: self.create_publisher(message_class(kind, "rclpy"), topic,
                                             latched if topic == "instruction" else 10)
                for topic, kind in observation_topics(render, bag).items()
            }
            self.clock = self.create_publisher(Clock, "/clock", 10)
            self.done = False
            self.logged = 0
            self._publish(self.sim.messages())
            # paced on the steady clock: with use_sim_time the node clock follows the /clock
            # that this very timer publishes, and would never move
            self.timer = self.create_timer(self.sim.period / float(values["rate"]), self._tick,
                                           clock=RosClock(clock_type=ClockType.STEADY_TIME))
            self.get_logger().info(
                f"simulating {scene.task} ({scene.variant}) from seed {self.sim.seed}, "
                f"{1.0 / self.sim.period:.0f} Hz of simulated time on {len(self.pubs)} topics")

        def _publish(self, batch: list[tuple[str, Any]]) -> None:
            self.clock.publish(Clock(clock=time_msg(self.sim.stamp_ns(), "rclpy")))
            for topic, msg in batch:
                self.pubs[topic].publish(msg)

        def _tick(self) -> None:
            if self.done:
                return
            batch = self.sim.tick()
            for end in self.sim.finished[self.logged:]:
                self.get_logger().info(f"episode seed {end.seed}: success={end.outcome.success}")
            self.logged = len(self.sim.finished)
            if self.episodes and self.logged >= self.episodes:
                self.done = True
                return
            self._publish(batch)

        def destroy_node(self) -> None:
            self.sim.close()
            super().destroy_node()

    del args
    return SimNode()


def _parser() -> argparse.ArgumentParser:
    lines = [f"  {name} (default {default!r}): {text}" for name, (default, text) in
             PARAMETERS.items()]
    return argparse.ArgumentParser(
        prog="ros2 run dreamx_phi_ros sim", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="The bimanual MuJoCo simulator live on a ROS 2 graph: scripted episodes "
                    "back to back, published on the observation/plan topic contract.",
        epilog="ROS parameters (--ros-args -p name:=value):\n" + "\n".join(lines))


def main(args: Sequence[str] | None = None) -> int:
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException
    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.utilities import remove_ros_args

    from dreamx_phi_ros.errors import ros_arguments_error

    argv = list(sys.argv[1:] if args is None else args)
    try:
        plain = remove_ros_args(["sim", *argv])
    except rclpy_implementation.RCLError as error:  # no such params file, `-p` without :=
        print(f"sim: error: {ros_arguments_error(error)}", file=sys.stderr)
        return 2
    _parser().parse_args(plain[1:])  # --help exits here
    rclpy.init(args=["sim", *argv])
    node = None
    try:
        node = make_node()
        while rclpy.ok() and not node.done:
            rclpy.spin_once(node, timeout_sec=0.1)
    except SimError as error:
        print(f"sim: error: {error}", file=sys.stderr)
        return 2
    except ParameterException as error:  # rclpy refused a value: type, range
        print(f"sim: error: bad parameter: {error}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A signal can shut the context down between rclpy.ok() and spin_once's wait set; the
        # resulting "context is not valid" error is that shutdown. Others are real errors.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
