"""The live view (`hrmr launch --foxglove`): what a Foxglove app connecting over WebSocket
gets, checked with a real client (the `websockets` package) speaking Foxglove's protocol."""

from __future__ import annotations

import contextlib
import json
import math
import socket
import subprocess
import time

import pytest

from tests.test_ros_robustness import HRMR, _end, _scenario_file, write_policy

SUBPROTOCOL = "foxglove.sdk.v1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FoxgloveClient:
    """Connects, collects advertised channels, subscribes to some, keeps their payloads."""

    def __init__(self, port: int, deadline_s: float = 30.0):
        from websockets.sync.client import connect

        end = time.monotonic() + deadline_s
        while True:
            try:
                connection = connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                     open_timeout=2)
                break
            except OSError:
                assert time.monotonic() < end, f"no Foxglove server on port {port}"
                time.sleep(0.2)
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(connection)
        self.closed = False
        self.server_info: dict | None = None
        self.channels: dict[str, dict] = {}
        self.subscribed: dict[int, str] = {}  # subscription id -> topic
        self.payloads: dict[str, list[tuple[int, bytes]]] = {}

    def pump(self, want: set[str], timeout_s: float, spin=None) -> None:
        """Read until every topic in `want` has delivered a message (or the time is up, or
        the server closes), subscribing to each as it is advertised; `spin()` runs between
        reads.  A subscription that delivered nothing is sent again every second: the server
        can refuse one for a channel it advertised a moment before ("unknown channel")."""
        from websockets.exceptions import ConnectionClosed

        end = time.monotonic() + timeout_s
        retry_at = time.monotonic() + 1.0
        while time.monotonic() < end and not want <= set(self.payloads):
            if spin is not None:
                spin()
            if time.monotonic() > retry_at:
                retry_at = time.monotonic() + 1.0
                self._subscribe([c for t, c in self.channels.items()
                                 if t in want and t not in self.payloads])
            try:
                frame = self.ws.recv(timeout=0.05)
            except TimeoutError:
                continue
            except ConnectionClosed:  # the run is over and the view has stopped
                self.closed = True
                return
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    for channel in msg["channels"]:
                        self.channels[channel["topic"]] = channel
                    self._subscribe([c for c in msg["channels"] if c["topic"] in want])
            elif frame[0] == 1:  # message data: op, subscription id, log time, payload
                sub_id = int.from_bytes(frame[1:5], "little")
                log_time = int.from_bytes(frame[5:13], "little")
                topic = self.subscribed[sub_id]
                self.payloads.setdefault(topic, []).append((log_time, bytes(frame[13:])))

    def _subscribe(self, channels: list[dict]) -> None:
        subs = []
        for channel in channels:
            sub_id = len(self.subscribed) + 1
            self.subscribed[sub_id] = channel["topic"]
            subs.append({"id": sub_id, "channelId": channel["id"]})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        self._stack.close()


def test_view_forwards_ros_bytes_and_leaves_the_protocol_out(ros_domain):
    """In-process: a topic of a standard type arrives in Foxglove as the CDR that was sent,
    with its ros2msg schema; the step protocol's topics are not advertised."""
    import rclpy
    from hrmr_msgs.msg import RobotCommand
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message

    from hrmr_nodes.foxglove_view import FoxgloveViewNode

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    view = FoxgloveViewNode(port=_free_port(), context=context)
    node = rclpy.create_node("publisher", context=context)
    odom = node.create_publisher(Odometry, "/robot_0/odom", 10)
    command = node.create_publisher(RobotCommand, "/robot_0/command", 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(view)
    executor.add_node(node)
    client = FoxgloveClient(view.port)

    def spin() -> None:
        msg = Odometry()
        msg.pose.pose.position.x = 1.25
        odom.publish(msg)
        command.publish(RobotCommand())
        executor.spin_once(timeout_sec=0.02)

    try:
        client.pump({"/robot_0/odom"}, 20.0, spin)
        assert client.server_info is not None and client.server_info["name"] == "hrmr-navi"
        channel = client.channels["/robot_0/odom"]
        assert (channel["encoding"], channel["schemaName"], channel["schemaEncoding"]) == (
            "cdr", "nav_msgs/msg/Odometry", "ros2msg")
        assert "geometry_msgs/PoseWithCovariance" in channel["schema"]
        _, payload = client.payloads["/robot_0/odom"][0]
        assert deserialize_message(payload, Odometry).pose.pose.position.x == 1.25
        assert "/robot_0/command" not in client.channels
        assert view.forwarded >= 1
    finally:
        client.close()
        executor.shutdown(timeout_sec=1.0)
        view.close()
        view.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.slow
def test_launch_serves_markers_and_odometry_in_sim_time(tmp_path, ros_domain):
    """`hrmr launch --foxglove PORT` (processes): a client attached during the run gets the
    simulator's markers and every robot's odometry, stamped with sim time; the run's result
    is unaffected and the view reports what it forwarded."""
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    from visualization_msgs.msg import MarkerArray

    port = _free_port()
    policy = write_policy(tmp_path / "p.pt", hops=1)
    launcher = subprocess.Popen(
        HRMR + ["launch", "--policy", str(policy), "--robots", "2", "--obstacles", "1",
                "--scenario-file", str(_scenario_file(tmp_path / "s.yaml", 600)),
                "--episodes", "2", "--domain-id", str(ros_domain), "--no-progress",
                "--foxglove", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    client = None
    try:
        client = FoxgloveClient(port, deadline_s=60)
        want = {"/markers", "/robot_0/odom", "/robot_1/odom"}
        client.pump(want, 60.0)
        assert want <= set(client.payloads), (set(client.channels), set(client.payloads),
                                              "run over" if client.closed else "timed out")
        client.pump({"/never"}, 1.0)  # a little more of the run
        times = [t for t, _ in client.payloads["/robot_0/odom"]]
        assert times == sorted(times) and times[-1] < 10**15  # sim time: not ns since 1970
        markers = deserialize_message(client.payloads["/markers"][-1][1], MarkerArray)
        assert len(markers.markers) >= 3  # robots, targets, the obstacle
        odom = deserialize_message(client.payloads["/robot_1/odom"][-1][1], Odometry)
        assert math.isfinite(odom.pose.pose.position.x) and odom.child_frame_id == "robot_1"
        assert not any(t.endswith(("/command", "/observation", "/comm"))
                       for t in client.channels)
        client.pump({"/never"}, 180.0)  # read on, as an app does, until the view closes
        assert client.closed, "the view did not close at the end of the run"
        out, _ = launcher.communicate(timeout=60)
    finally:
        if client is not None:
            client.close()
        _end(launcher)
    assert launcher.returncode == 0, out
    assert f"Foxglove live view: ws://127.0.0.1:{port}" in out
    forwarded = [line for line in out.splitlines() if line.startswith("foxglove:")
                 and line.endswith("messages forwarded")]
    assert forwarded and int(forwarded[0].split()[1]) > 0, out


def test_foxglove_port_is_checked():
    out = subprocess.run(HRMR + ["launch", "--foxglove", "0"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2
    assert "--foxglove must be a port in 1..65535, got 0" in out.stderr + out.stdout
