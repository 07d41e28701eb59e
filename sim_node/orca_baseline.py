"""The `orca` baseline: robots driven by RVO2 too, targets by optimal assignment.

Each env gets its own RVO2 simulator of the robots (agents 0..N-1) and the obstacles
(agents N..N+M-1, static ones as polygons).  Every step the robots' and obstacles' true states
are written into it, RVO2 computes the robots' new velocities, and those become unicycle
actions (speed, heading change within the bound).  The obstacles' own motion is the
environment's (they never see the robots).  Targets: `linear_sum_assignment` on the distances
at the start; re-run over the free targets if a robot's target gets taken by another robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from sim_node.env import BatchedNavEnv
from sim_node.episodes import static_polygon
from sim_node.observation import LocalObservation


@dataclass
class OrcaRobotParams:
    """The robots' own ORCA parameters."""

    neighbor_dist: float = 1.0
    """[m]"""
    max_neighbors: int = 10
    time_horizon: float = 2.0
    """[s]"""
    time_horizon_obst: float = 1.0
    """[s]"""
    safety_margin: float = 0.02
    """added to the robot radius inside ORCA [m]"""


class OrcaController:
    """Controller protocol implementation of the ORCA baseline (loops over envs: a baseline)."""

    def __init__(self, params: OrcaRobotParams | None = None):
        self.params = params or OrcaRobotParams()
        self.sims: list = []
        self.assigned: np.ndarray | None = None

    def reset(self, env: BatchedNavEnv) -> None:
        import pyrvo

        cfg, p = env.config, self.params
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
        self.assigned = np.zeros((env.num_envs, env.num_robots), dtype=np.int64)
        for b in range(env.num_envs):
            self._assign(env, b)

    def _assign(self, env: BatchedNavEnv, b: int) -> None:
        """Optimal assignment of the free targets to the active robots of env b."""
        robots = np.flatnonzero(env.active[b])
        free = np.flatnonzero(env.claimed_by[b] < 0)
        if len(robots) == 0 or len(free) == 0:
            return
        pos, targets = env.pos[b][robots], env.targets[b][free]
        cost = np.linalg.norm(pos[:, None, :] - targets[None, :, :], axis=-1)
        rows, cols = linear_sum_assignment(cost)
        self.assigned[b, robots[rows]] = free[cols]

    def act(
        self, env: BatchedNavEnv, obs: LocalObservation
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg = env.config
        B, N, M = env.num_envs, env.num_robots, env.num_moving
        opos = env.obstacle_traj[np.arange(B), env.t]
        ovel = env.obstacle_traj_vel[np.arange(B), env.t]
        want = np.zeros((B, N, 2))
        for b in np.flatnonzero(env.running):
            taken = env.claimed_by[b][self.assigned[b]] >= 0
            if np.any(taken & env.active[b]):
                self._assign(env, b)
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
