"""The recorder writes a ROS 2 MCAP bag that independent readers decode, even when killed."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hrmr_msgs_py.convert import to_msg
from hrmr_msgs_py.samples import message_class, sample_data
from hrmr_nodes.bag_reader import iter_messages

pytestmark = pytest.mark.slow


def _publish_until_recorded(context, recorder, count: int) -> list:
    import rclpy

    from hrmr_msgs_py.qos import COMM_QOS, CONTROL_QOS

    node = rclpy.create_node("recorder_test_publisher", context=context)
    rng = np.random.default_rng(5)
    Comm, Obs = message_class("CommMessage"), message_class("Observation")
    comm_pub = node.create_publisher(Comm, "/comm", COMM_QOS)
    obs_pub = node.create_publisher(Obs, "/robot_0/observation", CONTROL_QOS)
    deadline = time.monotonic() + 20
    while comm_pub.get_subscription_count() == 0 or obs_pub.get_subscription_count() == 0:
        assert time.monotonic() < deadline, "recorder did not subscribe within 20 s"
        assert recorder.poll() is None, "recorder died"
        time.sleep(0.05)
    sent = []
    for step in range(count):
        obs = sample_data(Obs, rng, rows=2)
        obs["step"] = step
        obs_pub.publish(to_msg(Obs, obs))
        comm = sample_data(Comm, rng, rows=128)
        comm["step"] = step
        comm_pub.publish(to_msg(Comm, comm))
        sent.append(step)
        time.sleep(0.01)
    time.sleep(1.5)  # past the recorder's flush period
    node.destroy_node()
    return sent


def _start_recorder(path: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hrmr_nodes.recorder", "--output", str(path)])


def test_recorder_writes_decodable_bag(tmp_path: Path, ros_domain: int) -> None:
    """A rosbag2 folder (issue 14): metadata.yaml that rosbags' rosbag2 reader (the format's
    independent implementation) opens, and the MCAP inside it."""
    import rclpy

    folder = tmp_path / "run"
    recorder = _start_recorder(folder)
    path = folder / "run_0.mcap"
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        sent = _publish_until_recorded(context, recorder, 30)
    finally:
        rclpy.shutdown(context=context)
        recorder.send_signal(signal.SIGINT)
        assert recorder.wait(timeout=15) == 0
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas["hrmr_msgs/msg/Observation"] == "ros2msg"
        channels = {c.topic: c for c in summary.channels.values()}
        assert channels["/comm"].message_encoding == "cdr"
        assert "reliability: 1" in channels["/robot_0/observation"].metadata["offered_qos_profiles"]
        steps = {"/robot_0/observation": [], "/comm": []}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            if channel.topic in steps:
                steps[channel.topic].append(decoded.step)
    assert steps["/robot_0/observation"] == sent  # reliable: every one, in order
    assert len(steps["/comm"]) >= 0.9 * len(sent)  # best effort
    from rosbags.highlevel import AnyReader  # an independent reader of ROS 2 bags

    with AnyReader([path]) as bag:
        topics = {c.topic for c in bag.connections}
        assert "/robot_0/observation" in topics
    from rosbags.rosbag2 import Reader

    with Reader(folder) as bag:
        counts = {c.topic: c.msgcount for c in bag.connections}
        assert counts["/robot_0/observation"] == len(sent) == sum(
            1 for c, _, _ in bag.messages() if c.topic == "/robot_0/observation")
        assert bag.message_count == summary.statistics.message_count
    from hrmr_nodes.bag_reader import iter_messages  # our own readers take the folder too

    assert sum(1 for t, _, _ in iter_messages(folder) if t == "/robot_0/observation") == len(sent)


def _killed_recording(tmp_path: Path, ros_domain: int) -> Path:
    """A bag of 20 observations whose recorder was SIGKILLed (no summary, no footer)."""
    import rclpy

    path = tmp_path / "killed.mcap"
    recorder = _start_recorder(path)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        _publish_until_recorded(context, recorder, 20)
    finally:
        rclpy.shutdown(context=context)
        recorder.kill()
        recorder.wait(timeout=10)
    return path


def test_killed_recorder_leaves_readable_file(tmp_path: Path, ros_domain: int) -> None:
    path = _killed_recording(tmp_path, ros_domain)
    steps = [m.step for topic, _, m in iter_messages(path) if topic == "/robot_0/observation"]
    assert steps == list(range(20)), "the killed recorder's flushed chunks lost messages"


def test_hrmr_bag_recover_completes_a_killed_recorders_file(tmp_path: Path,
                                                            ros_domain: int) -> None:
    """The killed recorder's file has no summary/footer; `hrmr bag recover` writes one that
    the seeking readers (mcap's make_reader, rosbags) accept, with every flushed message."""
    import subprocess
    import sys

    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    path = _killed_recording(tmp_path, ros_domain)
    fixed = tmp_path / "fixed.mcap"
    out = subprocess.run([sys.executable, "-m", "hrmr_nodes.cli", "bag", "recover", str(path),
                          str(fixed)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "wrote" in out.stdout
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count >= 20
    with AnyReader([fixed]) as bag:
        steps = [bag.deserialize(raw, c.msgtype).step for c, _, raw in bag.messages()
                 if c.topic == "/robot_0/observation"]
    assert steps == list(range(20))
    bad = subprocess.run([sys.executable, "-m", "hrmr_nodes.cli", "bag", "recover",
                          str(tmp_path / "none.mcap"), str(fixed)], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "no such file" in bad.stderr
