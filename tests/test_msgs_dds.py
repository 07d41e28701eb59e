"""Every message type crosses between two real processes over Fast DDS, intact."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from hrmr_msgs_py.convert import from_msg
from hrmr_msgs_py.samples import MESSAGE_TYPES, message_class
from tests.dds_sample_publisher import samples
from tests.test_msgs_convert import assert_same

pytestmark = pytest.mark.slow
PUBLISHER = Path(__file__).with_name("dds_sample_publisher.py")


def test_every_type_crosses_processes(ros_domain: int) -> None:
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    seed = 1234
    child = subprocess.Popen([sys.executable, str(PUBLISHER), str(seed), "30"])
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        node = rclpy.create_node("sample_receiver", context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        received: dict[str, dict] = {}
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        for name in MESSAGE_TYPES:
            node.create_subscription(
                message_class(name), f"/selftest/{name}",
                lambda msg, name=name: received.setdefault(name, from_msg(msg)), qos,
            )
        deadline = time.monotonic() + 25.0
        while len(received) < len(MESSAGE_TYPES) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        missing = sorted(set(MESSAGE_TYPES) - set(received))
        assert not missing, f"not received within 25 s: {missing}"
        for name, data in samples(seed).items():
            assert_same(data, received[name], name)
    finally:
        child.kill()
        child.wait(timeout=10)
        rclpy.shutdown(context=context)
