"""The recorder node: every topic of the running system into one MCAP file (a ROS 2 bag).

It taps every topic as it appears (`TopicTap`: raw CDR, a QoS compatible with the
publishers) and stores the publishers' QoS in the channel metadata as rosbag2 does.  Log
times are sim time, the latest /clock received (as `ros2 bag record --use-sim-time`; 0
before the first), so that a bag plays back at the simulation's pace; `--wall-clock` logs
wall time instead.  Run it as its own process:

    python -m hrmr_nodes.recorder --output runs/latest [--ros-args -p ...]
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from hrmr_msgs_py.convert import message_class
from hrmr_msgs_py.qos import rosbag2_qos_yaml
from hrmr_nodes.bag_writer import BagWriter
from hrmr_nodes.launcher_watch import launcher_watch
from hrmr_nodes.teardown import bounded_teardown

IGNORED_TOPICS = frozenset({"/parameter_events"})


class TopicTap(Node):
    """Every topic of the running system, raw, as it appears: the recorder's and the live
    view's common part.

    It discovers topics (every `discovery_period_s`), subscribes to each in raw mode (CDR
    bytes, no decode) with a QoS compatible with its publishers, and tracks sim time (the
    latest /clock; 0 before the first).  Subclasses say which topics they want
    (`open_topic`) and what to do with each message (`on_message`)."""

    def __init__(self, name: str, discovery_period_s: float = 0.25, context=None):
        super().__init__(name, context=context)
        from rosgraph_msgs.msg import Clock

        from hrmr_msgs_py import topics
        from hrmr_msgs_py.qos import CLOCK_QOS

        self.clock_ns = 0
        self.create_subscription(Clock, topics.CLOCK, self._on_clock, CLOCK_QOS)
        self._tapped: dict[str, object] = {}
        self.create_timer(discovery_period_s, self.discover)

    def discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self._tapped or topic in IGNORED_TOPICS or len(types) != 1:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue
            try:
                msg_class = message_class(types[0])
            except (ImportError, AttributeError, ValueError):
                self.get_logger().warning(f"not tapping {topic}: unknown type {types[0]}")
                self._tapped[topic] = None
                continue
            offered = [info.qos_profile for info in publishers]
            if not self.open_topic(topic, types[0], offered):
                self._tapped[topic] = None
                continue
            self._tapped[topic] = self.create_subscription(
                msg_class, topic, lambda cdr, topic=topic: self.on_message(topic, cdr),
                _compatible_qos(offered), raw=True,
            )
            self.get_logger().debug(f"tapping {topic} [{types[0]}]")

    def _on_clock(self, msg) -> None:
        self.clock_ns = max(self.clock_ns, msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)

    def open_topic(self, topic: str, type_name: str, offered: list[QoSProfile]) -> bool:
        """Prepare for `topic`; False: leave it alone."""
        raise NotImplementedError

    def on_message(self, topic: str, cdr: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class RecorderNode(TopicTap):
    def __init__(self, output: Path, discovery_period_s: float = 0.25, context=None,
                 sim_time: bool = True, description: dict[str, str] | None = None):
        output = Path(output)
        if output.suffix == ".mcap":  # a bare MCAP file
            self.bag = BagWriter(output)
        else:  # a rosbag2 folder: OUTPUT/OUTPUT_0.mcap + metadata.yaml
            output.mkdir(parents=True, exist_ok=True)
            self.bag = BagWriter(output / f"{output.name}_0.mcap", folder=output,
                                 custom_data=description)
        self.sim_time = sim_time
        super().__init__("recorder", discovery_period_s, context)
        self.create_timer(0.1, self.bag.flush_if_due)  # idle topics still reach the disk
        self.discover()

    def open_topic(self, topic: str, type_name: str, offered: list[QoSProfile]) -> bool:
        self.bag.add_channel(topic, type_name, "".join(rosbag2_qos_yaml(q) for q in offered))
        return True

    def on_message(self, topic: str, cdr: bytes) -> None:
        now = time.time_ns()
        self.bag.write(topic, cdr, self.clock_ns if self.sim_time else now, now)

    def close(self) -> None:
        self.bag.close()


def _compatible_qos(offered: list[QoSProfile]) -> QoSProfile:
    """Reliable only if every publisher is; transient local only if every publisher is."""
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        depth=1000,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    args_without_ros = rclpy.utilities.remove_ros_args(argv)[1:]
    parser = argparse.ArgumentParser(prog="python -m hrmr_nodes.recorder", description=__doc__)
    parser.add_argument("--output", type=Path, required=True,
                        help="rosbag2 folder to write (metadata.yaml + MCAP), or a bare FILE.mcap")
    parser.add_argument("--describe", default="{}", metavar="JSON",
                        help="string pairs for the rosbag2 metadata's custom_data (the run)")
    parser.add_argument("--wall-clock", action="store_true",
                        help="log wall time instead of sim time (/clock)")
    args = parser.parse_args(args_without_ros)
    rclpy.init(args=argv)
    import json

    description = {str(k): str(v) for k, v in json.loads(args.describe).items()}
    node = RecorderNode(args.output, sim_time=not args.wall_clock, description=description)
    spin_until_stopped(node, lambda: f"recorder: {node.bag.messages_written} messages -> "
                                     f"{args.output}")
    return 0


def spin_until_stopped(node: TopicTap, report) -> None:
    """A tap's process: spin until Ctrl-C or SIGTERM, then close it (its file or server),
    print `report()` and shut down."""
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    orphaned = launcher_watch(node.get_name(), stop)
    try:
        while rclpy.ok() and not stop:
            rclpy.spin_once(node, timeout_sec=0.1)
            orphaned()
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.close()
        print(report(), flush=True)
        bounded_teardown(node.get_name(), node)


if __name__ == "__main__":
    raise SystemExit(main())
