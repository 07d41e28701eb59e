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


def _profile(depth: int, reliable: bool, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


STATE_QOS = _profile(depth=5, reliable=False)
COMM_QOS = _profile(depth=1000, reliable=False)  # a burst of junk must not push out real ones
CONTROL_QOS = _profile(depth=10, reliable=True)
EXPERIENCE_QOS = _profile(depth=1000, reliable=True)
RESULT_QOS = _profile(depth=1000, reliable=True, latched=True)
POLICY_QOS = _profile(depth=1, reliable=True, latched=True)
CLOCK_QOS = _profile(depth=1, reliable=False)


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
