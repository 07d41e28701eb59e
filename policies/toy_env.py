"""A small numpy stand-in for `sim_node.BatchedNavEnv` with the same API (issue 3's contract).

Used by the policy tests and by `hrmr train --env toy` while the simulator core is missing or
changing.  Same observation builder, kinematics (unicycle), claiming rule and reward terms
(Eq. 11-12, with the scenario's coefficients); obstacles move at constant velocity and bounce
off the walls instead of following ORCA.  Dimension 0 is the environment, 1 the robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_node.observation import LocalObservation, build_local_observation


@dataclass
class EpisodeRecord:
    env_index: int
    success: bool
    collision: bool
    steps: int

    @property
    def outcome(self) -> str:
        return "success" if self.success else "collision" if self.collision else "timeout"


@dataclass
class StepResult:
    obs: LocalObservation
    reward: np.ndarray
    robot_done: np.ndarray
    episode_done: np.ndarray
    truncated: np.ndarray
    episodes: list


class ToyNavEnv:
    """B square-crossing episodes with N robots, N targets, M straight-line obstacles."""

    def __init__(self, config, num_envs: int, seed: int = 0, auto_reset: bool = True):
        self.config = config
        self.num_envs = num_envs
        self.auto_reset = auto_reset
        self.rng = np.random.default_rng(seed)
        self.n = config.num_robots
        self.m = config.n_obstacles

    def _reset_envs(self, idx: np.ndarray) -> None:
        c, k = self.config, len(idx)
        half = c.arena_size / 2 - c.robot_radius
        self.pos[idx] = self.rng.uniform(-half, half, (k, self.n, 2))
        self.theta[idx] = self.rng.uniform(-np.pi, np.pi, (k, self.n))
        self.vel[idx] = 0.0
        self.targets[idx] = self.rng.uniform(-half, half, (k, self.n, 2))
        self.obst[idx, :, 0:2] = self.rng.uniform(-half, half, (k, self.m, 2))
        ang = self.rng.uniform(-np.pi, np.pi, (k, self.m))
        speed = self.rng.uniform(0.1, 0.2, (k, self.m))
        self.obst[idx, :, 2] = speed * np.cos(ang)
        self.obst[idx, :, 3] = speed * np.sin(ang)
        self.obst[idx, :, 4] = np.clip(self.rng.normal(0.1, 0.02, (k, self.m)), 0.05, 0.2)
        self.claimed[idx] = False
        self.arrived[idx] = False
        self.active[idx] = True
        self.collided[idx] = False
        self.t[idx] = 0
        self.prev_goal[idx] = np.nan

    def reset(self, seed: int | None = None) -> LocalObservation:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        b, n, m = self.num_envs, self.n, self.m
        self.pos = np.zeros((b, n, 2))
        self.theta = np.zeros((b, n))
        self.vel = np.zeros((b, n, 2))
        self.targets = np.zeros((b, n, 2))
        self.obst = np.zeros((b, m, 5))
        self.claimed = np.zeros((b, n), dtype=bool)
        self.arrived = np.zeros((b, n), dtype=bool)
        self.active = np.ones((b, n), dtype=bool)
        self.collided = np.zeros((b, n), dtype=bool)
        self.t = np.zeros(b, dtype=np.int64)
        self.prev_goal = np.full((b, n), np.nan)
        self._reset_envs(np.arange(b))
        return self._observe()

    def _observe(self) -> LocalObservation:
        c = self.config
        states = np.concatenate(
            [
                self.pos,
                self.vel,
                self.theta[..., None],
                np.full(self.theta.shape + (1,), c.robot_radius),
            ],
            axis=-1,
        )
        return build_local_observation(
            states,
            self.arrived,
            self.active,
            self.obst,
            np.ones(self.obst.shape[:2], dtype=bool),
            self.targets,
            self.claimed,
            c.v_pref,
            self.t / c.max_steps,
            c.detection_range,
            c.comm_range,
        )

    def step(self, speed, heading_change, target_index) -> StepResult:
        c, rw = self.config, self.config.reward
        b_idx = np.arange(self.num_envs)[:, None]
        act = self.active
        speed = np.clip(speed, 0.0, c.v_pref) * act
        self.theta = self.theta + np.clip(heading_change, -c.max_turn, c.max_turn) * act
        self.vel = speed[..., None] * np.stack([np.cos(self.theta), np.sin(self.theta)], -1)
        self.pos = self.pos + self.vel * c.dt
        half = c.arena_size / 2
        self.obst[..., 0:2] += self.obst[..., 2:4] * c.dt
        out = np.abs(self.obst[..., 0:2]) > half
        self.obst[..., 2:4] *= np.where(out, -1.0, 1.0)
        self.t += 1
        sel = self.targets[b_idx, np.clip(target_index, 0, self.n - 1)]
        goal = np.linalg.norm(sel - self.pos, axis=-1)
        # claiming: nearest free target within d_min
        d_all_t = np.linalg.norm(self.targets[:, None] - self.pos[:, :, None], axis=-1)
        reward = np.zeros((self.num_envs, self.n))
        newly = np.zeros_like(self.arrived)
        for i in range(self.n):
            d = np.where(self.claimed, np.inf, d_all_t[:, i])
            j = d.argmin(-1)
            hit = act[:, i] & (d[np.arange(self.num_envs), j] < c.d_min)
            self.claimed[np.flatnonzero(hit), j[hit]] = True
            newly[:, i] = hit
        rr = np.linalg.norm(self.pos[:, :, None] - self.pos[:, None], axis=-1)
        rr[:, np.arange(self.n), np.arange(self.n)] = np.inf
        ro = np.linalg.norm(self.pos[:, :, None] - self.obst[:, None, :, 0:2], axis=-1)
        visible = (self.active | self.arrived)[:, None, :]
        hit_r = ((rr < 2 * c.robot_radius) & visible).any(-1)
        hit_o = (ro < c.robot_radius + self.obst[:, None, :, 4]).any(-1)
        collided = act & ~newly & (hit_r | hit_o)
        mean_goal = goal.mean(-1, keepdims=True)
        prev = np.where(np.isnan(self.prev_goal), mean_goal, self.prev_goal)
        reward = -rw.distance_coef * goal.sum(-1, keepdims=True) + rw.progress_coef * (
            prev - mean_goal
        )
        reward = np.where(newly, rw.arrival - rw.alpha * self.t[:, None] / c.max_steps, reward)
        reward = np.where(collided, rw.collision, reward)
        self.prev_goal = np.broadcast_to(mean_goal, goal.shape).copy()
        robot_done = act & (newly | collided)
        self.arrived |= newly
        self.collided |= collided
        self.active = act & ~robot_done
        truncated = (self.t >= c.max_steps) & self.active.any(-1)
        episode_done = ~self.active.any(-1) | truncated | self.collided.any(-1)
        records = []
        for b in np.flatnonzero(episode_done):
            records.append(
                EpisodeRecord(
                    int(b),
                    bool(self.arrived[b].all()),
                    bool(self.collided[b].any()),
                    int(self.t[b]),
                )
            )
        if self.auto_reset and episode_done.any():
            self._reset_envs(np.flatnonzero(episode_done))
        return StepResult(
            self._observe(),
            (reward * act).astype(np.float32),
            robot_done,
            episode_done,
            truncated,
            records,
        )
