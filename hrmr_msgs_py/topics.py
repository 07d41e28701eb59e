"""Every topic name of the system, in one place.

Per-robot topics live in the robot's namespace `/robot_<i>`; a simulator group that shares a
trainer with others gets a prefix `/env_<k>` in front of all of its topics.  Nodes take names
from here and nowhere else, so moving a namespace moves everything.
"""

from __future__ import annotations

CLOCK = "/clock"  # rosgraph_msgs/Clock: simulation time; never prefixed (one clock per domain)
POLICY_UPDATE = "/policy_update"  # hrmr_msgs/PolicyUpdate: trainer -> every robot of every group

# Topics of one simulator group (relative to the group prefix).
WORLD_STATE = "world_state"  # hrmr_msgs/WorldState, simulator -> recorder, trainer
EPISODE_RESULT = "episode_result"  # hrmr_msgs/EpisodeResult, simulator -> launcher, recorder
MARKERS = "markers"  # visualization_msgs/MarkerArray, simulator -> Foxglove
COMM = "comm"  # hrmr_msgs/CommMessage: the shared radio channel; receivers filter by range
OBSTACLES = "obstacles"  # geometry_msgs/PoseArray: obstacle positions, for any ROS tool

# Topics of one robot (relative to its namespace).
OBSERVATION = "observation"  # hrmr_msgs/Observation, simulator -> robot
COMMAND = "command"  # hrmr_msgs/RobotCommand, robot -> simulator
TRANSITION = "transition"  # hrmr_msgs/Transition, robot -> trainer (training mode)
ODOM = "odom"  # nav_msgs/Odometry, simulator -> RViz / Foxglove / any ROS tool


def group_prefix(env: int | None = None) -> str:
    """'' for the default group, '/env_<k>' for simulator group k."""
    if env is None:
        return ""
    if env < 0:
        raise ValueError(f"simulator group index must be >= 0, got {env}")
    return f"/env_{env}"


def robot_namespace(robot_id: int, env: int | None = None) -> str:
    """Namespace of robot i's node: '/robot_<i>' (prefixed by its group when given)."""
    if robot_id < 0:
        raise ValueError(f"robot id must be >= 0, got {robot_id}")
    return f"{group_prefix(env)}/robot_{robot_id}"


def robot_topic(robot_id: int, name: str, env: int | None = None) -> str:
    """Absolute name of one of a robot's topics, e.g. robot_topic(3, OBSERVATION)."""
    if name not in (OBSERVATION, COMMAND, TRANSITION, ODOM):
        raise ValueError(f"{name!r} is not a per-robot topic")
    return f"{robot_namespace(robot_id, env)}/{name}"


def group_topic(name: str, env: int | None = None) -> str:
    """Absolute name of one of a simulator group's topics, e.g. group_topic(WORLD_STATE)."""
    if name not in (WORLD_STATE, EPISODE_RESULT, MARKERS, COMM, OBSTACLES):
        raise ValueError(f"{name!r} is not a simulator-group topic")
    return f"{group_prefix(env)}/{name}"
