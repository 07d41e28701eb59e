"""Child process of test_msgs_dds: publishes one sample of every hrmr_msgs type, repeatedly.

Run: python tests/dds_sample_publisher.py SEED SECONDS.  The samples come from the same seeded
generator the test uses, so the receiving process knows what must arrive.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy

from hrmr_msgs_py.convert import to_msg
from hrmr_msgs_py.samples import MESSAGE_TYPES, message_class, sample_data


def samples(seed: int) -> dict[str, dict]:
    rng = np.random.default_rng(seed)
    return {name: sample_data(message_class(name), rng, rows=4) for name in MESSAGE_TYPES}


def main() -> int:
    seed, seconds = int(sys.argv[1]), float(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node("sample_publisher")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    messages = {name: to_msg(message_class(name), data) for name, data in samples(seed).items()}
    publishers = {
        name: node.create_publisher(message_class(name), f"/selftest/{name}", qos)
        for name in MESSAGE_TYPES
    }
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for name, publisher in publishers.items():
            publisher.publish(messages[name])
        time.sleep(0.05)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
