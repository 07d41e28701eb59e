"""The live view: the run served to the Foxglove app over WebSocket (`hrmr launch --foxglove`).

Why: Foxglove reads ROS 2 messages natively (ros2msg schemas, CDR payloads), so the view
forwards the topics' bytes as they travel, like `foxglove_bridge` does, without decoding
them: the simulator's `visualization_msgs/MarkerArray` (the 3D panel), each robot's
`nav_msgs/Odometry`, the obstacles' `geometry_msgs/PoseArray`, `/clock`, the world state and
episode results.  The per-step protocol traffic (observations, commands, radio messages,
transitions) stays out: it is of no use to a viewer and is most of the bytes.  Log times are
sim time, so Foxglove's timeline is the simulation's.  The server is the `foxglove-sdk`
package's (Rust, from PyPI); Foxglove connects to ws://HOST:PORT ("Open connection",
"Foxglove WebSocket").  Run it as its own process:

    python -m hrmr_nodes.foxglove_view --port 8765 [--host 127.0.0.1]
"""

from __future__ import annotations

import argparse
import sys

import rclpy

from hrmr_msgs_py import topics
from hrmr_msgs_py.schemas import schema_text
from hrmr_nodes.recorder import TopicTap, spin_until_stopped

DEFAULT_PORT = 8765
PROTOCOL_TOPICS = frozenset({topics.OBSERVATION, topics.COMMAND, topics.TRANSITION, topics.COMM,
                             topics.POLICY_UPDATE.strip("/")})
"""last path parts of the topics the view leaves out (the step protocol)"""


def viewed(topic: str) -> bool:
    return topic.rsplit("/", 1)[-1] not in PROTOCOL_TOPICS


class FoxgloveViewNode(TopicTap):
    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 discovery_period_s: float = 0.25, context=None):
        import foxglove

        self._foxglove = foxglove
        self._fx_context = foxglove.Context()  # our own: another view in this process is apart
        self.server = foxglove.start_server(name="hrmr-navi", host=host, port=port,
                                            context=self._fx_context)
        self._channels: dict[str, object] = {}
        self.forwarded = 0
        super().__init__("foxglove_view", discovery_period_s, context)
        self.discover()

    @property
    def port(self) -> int:
        return int(self.server.port)

    def open_topic(self, topic: str, type_name: str, offered) -> bool:
        if not viewed(topic):
            return False
        foxglove = self._foxglove
        schema = foxglove.Schema(name=type_name, encoding="ros2msg",
                                 data=schema_text(type_name).encode())
        self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="cdr",
                                                 context=self._fx_context)
        return True

    def on_message(self, topic: str, cdr: bytes) -> None:
        self._channels[topic].log(bytes(cdr), log_time=self.clock_ns)
        self.forwarded += 1

    def close(self) -> None:
        self.server.stop()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    args_without_ros = rclpy.utilities.remove_ros_args(argv)[1:]
    parser = argparse.ArgumentParser(prog="python -m hrmr_nodes.foxglove_view",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default: %(default)s; 0.0.0.0 for every one)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help="WebSocket port (default: %(default)s, Foxglove's default)")
    args = parser.parse_args(args_without_ros)
    rclpy.init(args=argv)
    try:
        node = FoxgloveViewNode(args.host, args.port)
    except RuntimeError as err:  # e.g. the port is taken
        print(f"foxglove: cannot serve on {args.host}:{args.port} ({err})", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    print(f"serving ws://{args.host}:{node.port} (Foxglove: Open connection, Foxglove "
          "WebSocket)", flush=True)
    spin_until_stopped(node, lambda: f"foxglove: {node.forwarded} messages forwarded")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
