"""Child process of the robustness tests: prints the simulation time of every /clock message.

A process of its own, so that what earlier tests left in the pytest process's DDS state
cannot keep it from matching the simulator.  Prints `ready` once subscribed.
"""

from __future__ import annotations

import rclpy
from rosgraph_msgs.msg import Clock

from hrmr_msgs_py.qos import CLOCK_QOS


def main() -> None:
    rclpy.init()
    node = rclpy.create_node("clock_watcher")
    node.create_subscription(
        Clock, "/clock",
        lambda m: print(f"{m.clock.sec + 1e-9 * m.clock.nanosec:.6f}", flush=True), CLOCK_QOS)
    print("ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
