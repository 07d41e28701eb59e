"""The `orca` baseline: robots driven by RVO2 too, each towards a target picked by a rule.

Each env gets its own RVO2 simulator of the robots (agents 0..N-1) and the obstacles
(agents N..N+M-1, static ones as polygons).  Every step the robots' and obstacles' true states
are written into it, RVO2 computes the robots' new velocities, and those become unicycle
actions (speed, heading change within the bound).  The obstacles' own motion is the
environment's (they never see the robots).  The robots' ORCA parameters come from the
scenario's `robot_orca` section.

Target assignment (`assignment`), from most to least informed:
- `optimal`: `linear_sum_assignment` over every robot's true position at the start, re-run
  over the free targets when a robot's target is taken.  Centralised, global knowledge: an
  oracle no decentralised robot has (the paper's ORCA row does not say how it assigns).
- `nearest`: every step each robot heads for its nearest free target (decentralised: only
  its own position and the claimed flags every robot observes).
- `paired`: each robot keeps the target generated for it (index i), and only when that one is
  claimed takes its nearest free target.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from sim_node.config import RobotOrcaConfig
from sim_node.env import BatchedNavEnv
from sim_node.episodes import static_polygon
from sim_node.observation import LocalObservation

ASSIGNMENTS = ("optimal", "nearest", "paired")


class OrcaController:
    """Controller protocol implementation of the ORCA baseline (loops over envs: a baseline).

    `params` overrides the scenario's `robot_orca` section (None: use the scenario's).
    """

    def __init__(self, params: RobotOrcaConfig | None = None, assignment: str = "optimal"):
        if assignment not in ASSIGNMENTS:
            raise ValueError(
                f"assignment must be one of {', '.join(ASSIGNMENTS)}, not {assignment!r}")
        self.params = params
        self.assignment = assignment
        self.sims: list = []
        self.assigned: np.ndarray | None = None

    def reset(self, env: BatchedNavEnv) -> None:
        import pyrvo

        cfg = env.config
        p = self.params or cfg.robot_orca
        self.sims = []
        for b in range(env.num_envs):
            sim = pyrvo.RVOSimulator()
            sim.set_time_step(cfg.dt)
            for i in range(env.num_robots):
                sim.add_agent(
                    (float(env.pos[b, i, 0]), float(env.pos[b, i, 1])),
                    p.neighbor_dist, p.max_neighbors, p.time_horizon, p.time_horizon_obst,
                    cfg.robot_radius + p.safety_margin, cfg.v_pref, (0.0, 0.0),
                )
            spec = env.specs[b]
            for j in range(env.num_moving):
                sim.add_agent(
                    (float(spec.obstacle_start[j, 0]), float(spec.obstacle_start[j, 1])),
                    p.neighbor_dist, p.max_neighbors, p.time_horizon, p.time_horizon_obst,
                    float(spec.obstacle_radius[j]), float(spec.obstacle_v_pref[j]), (0.0, 0.0),
                )
            for k in range(env.num_static):
                sim.add_obstacle(static_polygon(spec.static_pos[k], float(spec.static_radius[k])))
            if env.num_static:
                sim.process_obstacles()
            self.sims.append(sim)
        self.assigned = np.tile(np.arange(env.num_robots, dtype=np.int64), (env.num_envs, 1))
        for b in range(env.num_envs):
            self._reassign(env, b, start=True)

    def _reassign(self, env: BatchedNavEnv, b: int, start: bool = False) -> None:
        """Update the targets of env b's active robots by the assignment rule."""
        free = np.flatnonzero(env.claimed_by[b] < 0)
        robots = np.flatnonzero(env.active[b])
        if len(robots) == 0 or len(free) == 0:
            return
        if self.assignment == "optimal":
            taken = env.claimed_by[b][self.assigned[b, robots]] >= 0
            if not (start or taken.any()):
                return
            cost = np.linalg.norm(env.pos[b][robots][:, None, :] - env.targets[b][free][None],
                                  axis=-1)
            rows, cols = linear_sum_assignment(cost)
            self.assigned[b, robots[rows]] = free[cols]
            return
        if self.assignment == "paired":
            robots = robots[env.claimed_by[b][self.assigned[b, robots]] >= 0]
        d = np.linalg.norm(env.pos[b][robots][:, None, :] - env.targets[b][free][None], axis=-1)
        self.assigned[b, robots] = free[np.argmin(d, axis=1)]

    def act(
        self, env: BatchedNavEnv, obs: LocalObservation
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg = env.config
        B, N, M = env.num_envs, env.num_robots, env.num_moving
        opos, ovel, _ = env.obstacle_state()
        opos, ovel = opos[:, :M], ovel[:, :M]
        want = np.zeros((B, N, 2))
        for b in np.flatnonzero(env.running):
            self._reassign(env, b)
            sim = self.sims[b]
            goal = env.targets[b, self.assigned[b]]
            for i in range(N):
                sim.set_agent_position(i, (float(env.pos[b, i, 0]), float(env.pos[b, i, 1])))
                sim.set_agent_velocity(i, (float(env.vel[b, i, 0]), float(env.vel[b, i, 1])))
                pref = (0.0, 0.0)
                if env.active[b, i]:
                    dx, dy = goal[i] - env.pos[b, i]
                    d = math.hypot(dx, dy)
                    s = min(cfg.v_pref, d / cfg.dt) / d if d > 1e-9 else 0.0
                    pref = (float(dx * s), float(dy * s))
                sim.set_agent_pref_velocity(i, pref)
            for j in range(M):
                v = (float(ovel[b, j, 0]), float(ovel[b, j, 1]))
                sim.set_agent_position(N + j, (float(opos[b, j, 0]), float(opos[b, j, 1])))
                sim.set_agent_velocity(N + j, v)
                sim.set_agent_pref_velocity(N + j, v)
            sim.do_step()
            for i in range(N):
                v = sim.get_agent_velocity(i)
                want[b, i] = (v.x, v.y)
        return velocity_to_unicycle(want, env.theta, cfg.max_turn, cfg.v_pref) + (
            self.assigned.copy(),)


def velocity_to_unicycle(
    velocity: np.ndarray, theta: np.ndarray, max_turn: float, v_pref: float
) -> tuple[np.ndarray, np.ndarray]:
    """Wanted world velocities (B, N, 2) -> (speed, heading change) within the bounds: turn
    towards the wanted heading as far as allowed, speed = the wanted velocity projected on the
    new heading."""
    speed = np.linalg.norm(velocity, axis=-1)
    wanted = np.arctan2(velocity[..., 1], velocity[..., 0])
    diff = np.mod(wanted - theta + np.pi, 2 * np.pi) - np.pi
    turn = np.where(speed > 1e-9, np.clip(diff, -max_turn, max_turn), 0.0)
    speed = np.clip(speed * np.maximum(np.cos(diff - turn), 0.0), 0.0, v_pref)
    return speed, turn
