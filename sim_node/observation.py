"""The local observation every robot acts on: the contract between simulator, model and ROS nodes.

Dimension 0 is the environment (B), dimension 1 the robot (N).  All features are in the
observing robot's own frame: x along its heading theta, y to its left; world vectors are
rotated by -theta.  Observed agents are sorted by distance (nearest first) and padded at the
end; masks say which rows are real.  Padded rows are zero.

Feature layouts (columns):
  ego        EGO_DIM    [vx, vy, radius, v_pref, t / t_limit, arrived]
  robots     ROBOT_DIM  [dx, dy, vx, vy, radius, distance, arrived]
  obstacles  OBST_DIM   [dx, dy, vx, vy, radius, distance]
  targets    TARGET_DIM [dx, dy, distance, claimed]
Units: m, m/s; distance is centre to centre; flags are 0/1.

The same function builds it in the batched core and, from one `hrmr_msgs/Observation`, in the
robot node, so that a ROS rollout and an in-process rollout see identical numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EGO_DIM = 6
ROBOT_DIM = 7
OBST_DIM = 6
TARGET_DIM = 4


@dataclass
class LocalObservation:
    """Padded per-robot observations of B environments with N robots each.

    Shapes: ego (B, N, EGO_DIM); robots (B, N, R, ROBOT_DIM) with R = N - 1 slots;
    obstacles (B, N, O, OBST_DIM) with O = moving + static obstacles; targets
    (B, N, T, TARGET_DIM); masks are bool of the same leading shapes; robot_ids (B, N, R)
    int64 index of each observed robot, -1 in padding; comm_mask (B, N, N) bool, True where
    robot j is within communication range of robot i (never i itself); active (B, N) bool,
    True while the robot still acts (not arrived, not collided).  Float arrays are float32.
    """

    ego: np.ndarray
    robots: np.ndarray
    robots_mask: np.ndarray
    robot_ids: np.ndarray
    obstacles: np.ndarray
    obstacles_mask: np.ndarray
    targets: np.ndarray
    targets_mask: np.ndarray
    comm_mask: np.ndarray
    active: np.ndarray

    @property
    def num_envs(self) -> int:
        return int(self.ego.shape[0])

    @property
    def num_robots(self) -> int:
        return int(self.ego.shape[1])
