"""The world in standard ROS messages, for tools that know nothing of hrmr_msgs.

Why: RViz, Foxglove's 3D and plot panels, `ros2 topic echo` and any nav stack read
`nav_msgs/Odometry` and `geometry_msgs/PoseArray`; our own `WorldState` needs our package.
Frame `world` (the arena, centred at the origin); each robot's child frame `robot_<i>`.
"""

from __future__ import annotations

import math

import numpy as np

FRAME_ID = "world"


def _stamp(msg_header, stamp_ns: int) -> None:
    msg_header.stamp.sec, msg_header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg_header.frame_id = FRAME_ID


def _yaw_quaternion(orientation, yaw: float) -> None:
    orientation.z = math.sin(yaw / 2.0)
    orientation.w = math.cos(yaw / 2.0)


def robot_odometry(frame: dict, stamp_ns: int) -> list:
    """One nav_msgs/Odometry per robot: pose (x, y, yaw) and twist in the robot's own frame
    (forward speed along x), as REP 105 has it."""
    from nav_msgs.msg import Odometry

    out = []
    for i, (pos, vel, theta) in enumerate(zip(frame["robot_pos"], frame["robot_vel"],
                                               frame["robot_theta"], strict=True)):
        msg = Odometry()
        _stamp(msg.header, stamp_ns)
        msg.child_frame_id = f"robot_{i}"
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(pos[0]), float(pos[1])
        _yaw_quaternion(msg.pose.pose.orientation, float(theta))
        c, s = math.cos(float(theta)), math.sin(float(theta))
        msg.twist.twist.linear.x = float(c * vel[0] + s * vel[1])
        msg.twist.twist.linear.y = float(-s * vel[0] + c * vel[1])
        out.append(msg)
    return out


def obstacle_poses(frame: dict, stamp_ns: int):
    """geometry_msgs/PoseArray of every obstacle's centre (moving first, then static)."""
    from geometry_msgs.msg import Pose, PoseArray

    msg = PoseArray()
    _stamp(msg.header, stamp_ns)
    for x, y in np.asarray(frame["obstacle_pos"], dtype=float):
        pose = Pose()
        pose.position.x, pose.position.y = float(x), float(y)
        pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg
