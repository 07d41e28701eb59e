"""The local observation every robot acts on: the contract between simulator, model and ROS nodes.

Dimension 0 is the environment (B), dimension 1 the robot (N).  All features are in the
observing robot's own frame: x along its heading theta, y to its left; world vectors are
rotated by -theta.  Observed agents are sorted by distance (nearest first) and padded at the
end; masks say which rows are real.  Padded rows are zero.

Feature layouts (columns):
  ego        EGO_DIM    [vx, vy, radius, v_pref, t / t_limit, arrived, last_turn]
  robots     ROBOT_DIM  [dx, dy, vx, vy, radius, distance, arrived,
                         intent_dx, intent_dy, intent_distance, has_intent]
  obstacles  OBST_DIM   [dx, dy, vx, vy, radius, distance]
  targets    TARGET_DIM [dx, dy, distance, claimed, rival, rival_distance, own_intent]
Units: m, m/s; distance is centre to centre; flags are 0/1; last_turn is the robot's own
heading change of the step before over max_turn (in [-1, 1], 0 before its first step).
Models without `last_turn` read the first EGO_DIM_BASE ego columns.

Intents (for target deconfliction): an observed active robot's intent is the target it is
heading for (its last command).  `intent_dx, intent_dy` locate that target from the
observer (its frame), `intent_distance` is the observed robot's own distance to it.  On the
target rows, `rival` says that some observed active robot heads for this target and
`rival_distance` is the smallest such robot's distance to it (0 without a rival), to compare
with the observer's own `distance`; `own_intent` marks the target the observer itself headed
for at its last command (all 0 before its first).  Only robots within detection range
contribute: what a neighbour announces, never global knowledge.  Models trained before
intents existed read the first ROBOT_DIM_BASE / TARGET_DIM_BASE columns only, models with
intents but without `own_intent` the first TARGET_DIM_INTENTS.

The same function builds it in the batched core and, from one `hrmr_msgs/Observation`, in the
robot node, so that a ROS rollout and an in-process rollout see identical numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EGO_DIM_BASE = 6
EGO_DIM = 7
ROBOT_DIM_BASE = 7
ROBOT_DIM = 11
OBST_DIM = 6
TARGET_DIM_BASE = 4
TARGET_DIM_INTENTS = 6
TARGET_DIM = 7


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


def nearest_obstacle_gap(ego, obstacles):
    """Surface gap [m] from each robot to its nearest observed obstacle: (..., ) from ego
    (..., EGO_DIM) and obstacles (..., O, OBST_DIM), O >= 1, numpy or torch alike.  Rows are
    sorted nearest first, so row 0 is the nearest; where its mask is False there is none."""
    nearest = obstacles[..., 0, :]
    return nearest[..., 5] - nearest[..., 4] - ego[..., 2]


def build_local_observation(
    robot_states: np.ndarray,
    robot_arrived: np.ndarray,
    robot_active: np.ndarray,
    obstacle_states: np.ndarray,
    obstacle_present: np.ndarray,
    targets: np.ndarray,
    target_claimed: np.ndarray,
    v_pref: float,
    t_fraction: np.ndarray,
    detection_range: float,
    comm_range: float,
    robot_intent: np.ndarray | None = None,
    rival_range: float | None = None,
    last_turn: np.ndarray | None = None,
) -> LocalObservation:
    """Build every robot's LocalObservation from world-frame arrays (pure numpy, batched).

    Args (world frame, m, m/s, rad):
      robot_states (B, N, 6): [px, py, vx, vy, theta, radius].
      robot_arrived (B, N) bool: the robot has claimed a target (it is parked there).
      robot_active (B, N) bool: the robot still acts.  Robots neither active nor arrived
        (collided and removed) are invisible to the others.
      obstacle_states (B, M, 5): [px, py, vx, vy, radius] of moving and static obstacles.
      obstacle_present (B, M) bool: which obstacle rows are real.
      targets (B, T, 2): target positions; target_claimed (B, T) bool.
      v_pref: robots' max speed [m/s]; t_fraction (B,): t / t_limit.
      detection_range: robots/obstacles at centre distance <= this are observed [m].
      comm_range: robots at centre distance <= this are communication neighbours [m].
      robot_intent (B, N) int: the target index each robot heads for, -1 if none (None: no
        robot has an intent).  Only active robots' intents are used.
      rival_range: the rival columns come from robots within this range [m] (None: those
        observed, within detection_range; a wider one is tools/policy_whatif.py's what-if).
      last_turn (B, N): each robot's own heading change of the step before / max_turn (None:
        zeros).

    Only what a robot can see enters its row, so the robot node can call this on one robot's
    `hrmr_msgs/Observation` (B = 1, N = the robot plus the robots it detected).
    """
    robot_states = np.asarray(robot_states, dtype=np.float64)
    B, N, _ = robot_states.shape
    pos = robot_states[..., 0:2]
    vel = robot_states[..., 2:4]
    theta = robot_states[..., 4]
    radius = robot_states[..., 5]
    arrived = np.asarray(robot_arrived, dtype=bool)
    active = np.asarray(robot_active, dtype=bool)
    visible = active | arrived
    cos = np.cos(theta)[:, :, None]
    sin = np.sin(theta)[:, :, None]

    def to_frame(vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotate world vectors (B, N, K, 2) of observer i by -theta_i."""
        x, y = vec[..., 0], vec[..., 1]
        return cos * x + sin * y, -sin * x + cos * y

    # ---- ego -------------------------------------------------------------------------------
    ego = np.zeros((B, N, EGO_DIM), dtype=np.float32)
    evx, evy = to_frame(vel[:, :, None, :])
    ego[..., 0] = evx[..., 0]
    ego[..., 1] = evy[..., 0]
    ego[..., 2] = radius
    ego[..., 3] = v_pref
    ego[..., 4] = np.broadcast_to(np.asarray(t_fraction, dtype=np.float64)[:, None], (B, N))
    ego[..., 5] = arrived
    if last_turn is not None:
        ego[..., 6] = last_turn

    # ---- other robots ----------------------------------------------------------------------
    rel = pos[:, None, :, :] - pos[:, :, None, :]  # (B, i, j, 2): j relative to i
    dist = np.linalg.norm(rel, axis=-1)
    not_self = ~np.eye(N, dtype=bool)[None]
    seen = not_self & visible[:, None, :] & (dist <= detection_range)
    comm_mask = not_self & visible[:, None, :] & visible[:, :, None] & (dist <= comm_range)
    R = max(N - 1, 0)
    key = np.where(seen, dist, np.inf)
    order = np.argsort(key, axis=-1, kind="stable")[..., :R]  # (B, N, R)
    robots_mask = np.take_along_axis(seen, order, axis=-1)
    rdx, rdy = to_frame(rel)
    rvx, rvy = to_frame(np.broadcast_to(vel[:, None, :, :], rel.shape))
    feats = np.stack(
        [
            rdx,
            rdy,
            rvx,
            rvy,
            np.broadcast_to(radius[:, None, :], dist.shape),
            dist,
            np.broadcast_to(arrived[:, None, :], dist.shape).astype(np.float64),
        ],
        axis=-1,
    )
    targets = np.asarray(targets, dtype=np.float64)
    T = targets.shape[1]
    if robot_intent is None:
        robot_intent = np.full((B, N), -1, dtype=np.int64)
    intent = np.asarray(robot_intent, dtype=np.int64)
    has_intent = active & (intent >= 0) & (intent < T)
    intent_pos = np.take_along_axis(targets, np.clip(intent, 0, max(T - 1, 0))[..., None],
                                    axis=1) if T else np.zeros((B, N, 2))
    irel = intent_pos[:, None, :, :] - pos[:, :, None, :]  # (B, i, j, 2): j's target from i
    idx_, idy_ = to_frame(irel)
    own_dist = np.linalg.norm(intent_pos - pos, axis=-1)  # (B, j)
    hmask = np.broadcast_to(has_intent[:, None, :], dist.shape)
    intent_feats = np.stack(
        [np.where(hmask, idx_, 0.0), np.where(hmask, idy_, 0.0),
         np.where(hmask, np.broadcast_to(own_dist[:, None, :], dist.shape), 0.0),
         hmask.astype(np.float64)],
        axis=-1,
    )
    feats = np.concatenate([feats, intent_feats], axis=-1)
    robots = np.take_along_axis(feats, order[..., None], axis=2)
    robots = np.where(robots_mask[..., None], robots, 0.0).astype(np.float32)
    robot_ids = np.where(robots_mask, order, -1).astype(np.int64)

    # ---- obstacles -------------------------------------------------------------------------
    obstacle_states = np.asarray(obstacle_states, dtype=np.float64)
    orel = obstacle_states[:, None, :, 0:2] - pos[:, :, None, :]  # (B, N, O, 2)
    odist = np.linalg.norm(orel, axis=-1)
    oseen = np.asarray(obstacle_present, dtype=bool)[:, None, :] & (odist <= detection_range)
    oorder = np.argsort(np.where(oseen, odist, np.inf), axis=-1, kind="stable")
    obstacles_mask = np.take_along_axis(oseen, oorder, axis=-1)
    odx, ody = to_frame(orel)
    ovx, ovy = to_frame(np.broadcast_to(obstacle_states[:, None, :, 2:4], orel.shape))
    ofeats = np.stack(
        [odx, ody, ovx, ovy, np.broadcast_to(obstacle_states[:, None, :, 4], odist.shape), odist],
        axis=-1,
    )
    obstacles = np.take_along_axis(ofeats, oorder[..., None], axis=2)
    obstacles = np.where(obstacles_mask[..., None], obstacles, 0.0).astype(np.float32)

    # ---- targets (all known, index order: target_index refers to these rows) ----------------
    trel = targets[:, None, :, :] - pos[:, :, None, :]
    tdx, tdy = to_frame(trel)
    tdist = np.linalg.norm(trel, axis=-1)
    claimed = np.broadcast_to(np.asarray(target_claimed, dtype=bool)[:, None, :], tdist.shape)
    # rivals: observed robots j (seen by i) heading for target t, and their distance to it
    heads_for = has_intent[:, :, None] & (intent[:, :, None] == np.arange(T)[None, None, :])
    d_jt = np.linalg.norm(pos[:, :, None, :] - targets[:, None, :, :], axis=-1)  # (B, j, T)
    announcers = seen if rival_range is None else (
        not_self & visible[:, None, :] & (dist <= rival_range))
    rival_d = np.where(announcers[..., None] & heads_for[:, None, :, :], d_jt[:, None, :, :],
                       np.inf)
    rival_dist = rival_d.min(axis=2, initial=np.inf)  # (B, i, T)
    rival = np.isfinite(rival_dist)
    tfeats = np.stack(
        [tdx, tdy, tdist, claimed.astype(np.float64), rival.astype(np.float64),
         np.where(rival, rival_dist, 0.0), heads_for.astype(np.float64)],
        axis=-1,
    ).astype(np.float32)
    targets_mask = np.ones(tdist.shape, dtype=bool)

    return LocalObservation(
        ego=ego,
        robots=robots,
        robots_mask=robots_mask,
        robot_ids=robot_ids,
        obstacles=obstacles,
        obstacles_mask=obstacles_mask,
        targets=tfeats,
        targets_mask=targets_mask,
        comm_mask=comm_mask,
        active=active.copy(),
    )
