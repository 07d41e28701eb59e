"""QoS profiles by meaning, and their rosbag2 form for MCAP channel metadata.

- state and communication: best effort, shallow: a late sample is worth nothing, the next one
  replaces it;
- lockstep control (observations, commands): reliable and shallow: the simulator waits for
  them, a loss costs a deadline;
- experience and policy updates: reliable; policy updates also transient-local so that a robot
  that starts late still gets the current weights;
- episode results: reliable and transient-local, so a late reader (launcher, recorder) still
  gets every result of the run.
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
COMM_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=64,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
EXPERIENCE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
RESULT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
POLICY_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)


def rosbag2_qos_yaml(profile: QoSProfile) -> str:
    """The `offered_qos_profiles` text rosbag2 stores in MCAP channel metadata for a profile."""
    never = "    sec: 2147483647\n    nsec: 4294967295\n"
    return (
        f"- history: {int(profile.history)}\n"
        f"  depth: {profile.depth}\n"
        f"  reliability: {int(profile.reliability)}\n"
        f"  durability: {int(profile.durability)}\n"
        f"  deadline:\n{never}"
        f"  lifespan:\n{never}"
        f"  liveliness: {int(profile.liveliness)}\n"
        f"  liveliness_lease_duration:\n{never}"
        f"  avoid_ros_namespace_conventions: false\n"
    )
