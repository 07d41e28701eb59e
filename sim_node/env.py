"""The batched core: B episodes of N robots stepped at once with numpy array operations.

Dimension 0 is the environment (B), dimension 1 the robot (N).  World frame, m, m/s, rad, s.
Moving obstacles follow RVO2 trajectories computed at reset (`sim_node.episodes`); the step
itself is pure array code, with no loop over robots or environments.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim_node.config import ScenarioConfig
from sim_node.episodes import ObstacleStepper, sample_episode
from sim_node.observation import LocalObservation, build_local_observation

OUTCOMES = ("running", "success", "collision", "timeout")


def closest_approach(rel_pos: np.ndarray, rel_vel: np.ndarray, horizon: float) -> np.ndarray:
    """Distance (...) at the closest approach within [0, horizon] s of two points at relative
    position rel_pos (..., 2) moving apart at rel_vel (..., 2)."""
    speed2 = (rel_vel * rel_vel).sum(axis=-1)
    t = np.clip(-(rel_pos * rel_vel).sum(axis=-1) / np.maximum(speed2, 1e-12), 0.0, horizon)
    return np.linalg.norm(rel_pos + rel_vel * t[..., None], axis=-1)


@dataclass
class StepResult:
    """What one batched step returns.  Per-step events are valid for every env; the episode
    fields (success ... extra_time) are valid where `episode_done`."""

    obs: LocalObservation
    """observation to act on next (for auto-reset envs: the first one of the new episode)"""
    reward: np.ndarray
    """(B, N) float32, Eq. 11-12; 0 for robots that were already done"""
    robot_done: np.ndarray
    """(B, N) bool: the robot finished this step (arrived, collided, or the episode ended)"""
    episode_done: np.ndarray
    """(B,) bool: the episode ended this step"""
    truncated: np.ndarray
    """(B,) bool: it ended because of the step limit"""
    final_obs: LocalObservation
    """observation at the end of this step, before any auto-reset (for bootstrapping)"""
    arrived: np.ndarray
    """(B, N) bool: robots that claimed a target this step"""
    collided: np.ndarray
    """(B, N) bool: robots that collided this step"""
    claimed: np.ndarray
    """(B, T) bool: targets claimed this step"""
    claimed_by: np.ndarray
    """(B, T) int64: robot holding each target after this step, -1 if free"""
    success: np.ndarray
    """(B,) bool: finished episode succeeded (every target claimed, no collision)"""
    collision: np.ndarray
    """(B,) bool: finished episode had a collision"""
    timeout: np.ndarray
    """(B,) bool: finished episode neither succeeded nor collided"""
    episode_id: np.ndarray
    """(B,) int64: id of the episode this step belonged to"""
    episode_steps: np.ndarray
    """(B,) int64: steps taken in that episode so far"""
    episode_reward: np.ndarray
    """(B,) float64: mean over robots of the undiscounted episode return"""
    arrival_time: np.ndarray
    """(B, N) float64: time of arrival [s], NaN if the robot did not arrive"""
    extra_time: np.ndarray
    """(B,) float64: mean over robots of arrival time - straight distance / v_pref [s]
    (NaN unless the episode succeeded)"""
    robot_return: np.ndarray = field(repr=False, default=None)
    """(B, N) float64: each robot's undiscounted episode return"""
    collision_kinds: np.ndarray = field(repr=False, default=None)
    """(B, 3) bool: this episode's collisions so far involved [a moving robot, a robot parked
    at its target, an obstacle] (why episodes fail, for the results' discussion)"""

    def records(self) -> list[dict]:
        """One plain dict per episode that finished this step (JSON-ready)."""
        out = []
        for b in np.flatnonzero(self.episode_done):
            outcome = "success" if self.success[b] else "collision" if self.collision[b] else (
                "timeout")
            out.append(
                {
                    "episode_id": int(self.episode_id[b]),
                    "outcome": outcome,
                    "steps": int(self.episode_steps[b]),
                    "episode_reward": float(self.episode_reward[b]),
                    "robot_returns": [float(x) for x in self.robot_return[b]],
                    "arrival_time": [None if np.isnan(x) else float(x) for x in
                                     self.arrival_time[b]],
                    "extra_time": None if np.isnan(self.extra_time[b]) else float(
                        self.extra_time[b]),
                    "collision_with": [name for name, hit in zip(
                        COLLISION_KINDS, self.collision_kinds[b], strict=True) if hit],
                }
            )
        return out


OBSTACLE_ROWS_AHEAD = 32
"""RVO2 steps computed at a time, beyond the row an episode needs"""
COLLISION_KINDS = ("robot", "parked robot", "obstacle")


class BatchedNavEnv:
    """B independent episodes of one scenario, stepped together.

    Episode k of seed S is the same episode whatever B is: `reset(seed)` loads episodes
    0..B-1 (or the given `episode_ids`), and with `auto_reset` every finished env loads the
    next unused id.  Without auto-reset a finished env freezes (zero reward, nothing moves)
    until the next `reset`.
    """

    def __init__(self, config: ScenarioConfig, num_envs: int, seed: int = 0,
                 auto_reset: bool = True):
        config.validate()
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config
        self.num_envs = B = int(num_envs)
        self.num_robots = N = config.num_robots
        self.num_targets = T = config.n_targets
        self.num_moving = M = config.n_obstacles
        self.num_static = S = config.num_static_obstacles
        self.seed = int(seed)
        self.auto_reset = auto_reset
        self._next_episode_id = 0
        L = config.max_steps
        self.pos = np.zeros((B, N, 2))
        self.vel = np.zeros((B, N, 2))
        self.theta = np.zeros((B, N))
        self.start = np.zeros((B, N, 2))
        self.targets = np.zeros((B, T, 2))
        self.active = np.zeros((B, N), dtype=bool)
        self.arrived = np.zeros((B, N), dtype=bool)
        self.collided = np.zeros((B, N), dtype=bool)
        self.claimed_by = np.full((B, T), -1, dtype=np.int64)
        self.robot_claim = np.full((B, N), -1, dtype=np.int64)
        self.selected = np.zeros((B, N), dtype=np.int64)
        self.intent = np.full((B, N), -1, dtype=np.int64)
        """(B, N) the target each robot last commanded, -1 before its first command: what it
        announces to the robots that observe it"""
        self.arrival_step = np.full((B, N), -1, dtype=np.int64)
        self.last_turn = np.zeros((B, N))
        """(B, N) each robot's heading change of the step before [rad]: the observation's
        last_turn column (over max_turn) and reward.turn_reversal read it"""
        self.robot_return = np.zeros((B, N))
        self.ep_collision = np.zeros(B, dtype=bool)
        self.ep_collision_kinds = np.zeros((B, len(COLLISION_KINDS)), dtype=bool)
        self.t = np.zeros(B, dtype=np.int64)
        self.running = np.zeros(B, dtype=bool)
        self.episode_id = np.full(B, -1, dtype=np.int64)
        self.outcome = np.zeros(B, dtype=np.int64)  # index into OUTCOMES
        self.obstacle_traj = np.zeros((B, L + 1, M, 2))
        self.obstacle_traj_vel = np.zeros((B, L + 1, M, 2))
        self.obstacle_rows_ready = np.zeros(B, dtype=np.int64)
        """(B,) rows 0..this of obstacle_traj hold the episode's RVO2 motion; later rows are
        computed as the episode reaches them (`ObstacleStepper`).  A test that writes the
        whole trajectory by hand sets it to max_steps."""
        self._obstacle_steppers: list[ObstacleStepper | None] = [None] * B
        self.obstacle_radius = np.zeros((B, M))
        self.static_pos = np.zeros((B, S, 2))
        self.static_radius = np.zeros((B, S))
        self.specs: list = [None] * B
        self.parked_visible = config.parked_robots == "obstacle"
        self._env_index = np.arange(B)

    def _distance_to_previous_goal(self, prev_pos: np.ndarray, previous_intent: np.ndarray
                                   ) -> np.ndarray:
        """(B, N) distance from where each robot was to the target it selected the step
        before; before its first selection, to its nearest target (a function of the state,
        so the first choice cannot be a windfall)."""
        d_all = np.linalg.norm(prev_pos[:, :, None, :] - self.targets[:, None, :, :], axis=-1)
        before = np.take_along_axis(d_all, np.maximum(previous_intent, 0)[..., None],
                                    axis=2)[..., 0]
        return np.where(previous_intent >= 0, before, d_all.min(axis=2))

    # ---- episodes --------------------------------------------------------------------------
    def reset(self, seed: int | None = None, episode_ids=None) -> LocalObservation:
        """Load new episodes into every env and return their first observations.

        `seed` restarts the episode numbering of that seed at 0; `episode_ids` (B,) picks the
        episodes explicitly (evaluation)."""
        if seed is not None:
            self.seed = int(seed)
            self._next_episode_id = 0
        if episode_ids is None:
            episode_ids = self._take_ids(self.num_envs)
        episode_ids = np.asarray(episode_ids, dtype=np.int64)
        if episode_ids.shape != (self.num_envs,):
            raise ValueError(f"episode_ids must have shape ({self.num_envs},)")
        self._load(self._env_index, episode_ids)
        return self.observe()

    def _take_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_episode_id, self._next_episode_id + n, dtype=np.int64)
        self._next_episode_id += n
        return ids

    def _load(self, envs: np.ndarray, ids: np.ndarray) -> None:
        """Generate episodes `ids` (RVO2 rollout, one library run per episode) into `envs`."""
        cfg = self.config
        for b, k in zip(envs.tolist(), ids.tolist(), strict=True):
            spec = sample_episode(cfg, self.seed, k)
            self.specs[b] = spec
            stepper = ObstacleStepper(cfg, spec)
            self._obstacle_steppers[b] = stepper
            self.obstacle_traj[b, 0] = stepper.start
            self.obstacle_traj_vel[b, 0] = 0.0
            self.obstacle_rows_ready[b] = 0
            self.pos[b] = spec.robot_start
            self.start[b] = spec.robot_start
            self.theta[b] = spec.robot_theta
            self.targets[b] = spec.targets
            self.obstacle_radius[b] = spec.obstacle_radius
            self.static_pos[b] = spec.static_pos
            self.static_radius[b] = spec.static_radius
        self.vel[envs] = 0.0
        self.active[envs] = True
        self.arrived[envs] = False
        self.collided[envs] = False
        self.claimed_by[envs] = -1
        self.robot_claim[envs] = -1
        self.selected[envs] = 0
        self.intent[envs] = -1
        self.arrival_step[envs] = -1
        self.last_turn[envs] = 0.0
        self.robot_return[envs] = 0.0
        self.ep_collision[envs] = False
        self.ep_collision_kinds[envs] = False
        self.t[envs] = 0
        self.running[envs] = True
        self.episode_id[envs] = ids
        self.outcome[envs] = 0

    # ---- state -----------------------------------------------------------------------------
    def obstacle_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Moving then static obstacles now: positions (B, M+S, 2), velocities, radii (B, M+S)."""
        B = self.num_envs
        self._compute_obstacle_rows()
        opos = self.obstacle_traj[self._env_index, self.t]
        ovel = self.obstacle_traj_vel[self._env_index, self.t]
        pos = np.concatenate([opos, self.static_pos], axis=1)
        vel = np.concatenate([ovel, np.zeros((B, self.num_static, 2))], axis=1)
        rad = np.concatenate([self.obstacle_radius, self.static_radius], axis=1)
        return pos, vel, rad

    def _compute_obstacle_rows(self) -> None:
        """Step RVO2 ahead for every env whose step count passed its computed rows."""
        for b in np.flatnonzero(self.t > self.obstacle_rows_ready).tolist():
            stepper = self._obstacle_steppers[b]
            stepper.fill(self.obstacle_traj[b], self.obstacle_traj_vel[b],
                         int(self.t[b]) + OBSTACLE_ROWS_AHEAD)
            self.obstacle_rows_ready[b] = stepper.rows_done

    def world_state(self) -> dict[str, np.ndarray]:
        """World-frame arrays for plotting, baselines and the ROS node (copies)."""
        opos, ovel, orad = self.obstacle_state()
        return {
            "robot_pos": self.pos.copy(),
            "robot_vel": self.vel.copy(),
            "robot_theta": self.theta.copy(),
            "robot_radius": np.full((self.num_envs, self.num_robots), self.config.robot_radius),
            "robot_start": self.start.copy(),
            "robot_active": self.active.copy(),
            "robot_arrived": self.arrived.copy(),
            "robot_collided": self.collided.copy(),
            "robot_claim": self.robot_claim.copy(),
            "selected_target": self.selected.copy(),
            "robot_intent": self.intent.copy(),
            "targets": self.targets.copy(),
            "target_claimed_by": self.claimed_by.copy(),
            "obstacle_pos": opos,
            "obstacle_vel": ovel,
            "obstacle_radius": orad,
            "num_moving_obstacles": np.int64(self.num_moving),
            "t": self.t.copy(),
            "time": self.t * self.config.dt,
            "running": self.running.copy(),
            "episode_id": self.episode_id.copy(),
        }

    def observe(self) -> LocalObservation:
        """Every robot's LocalObservation of the current state."""
        cfg = self.config
        B, N = self.num_envs, self.num_robots
        opos, ovel, orad = self.obstacle_state()
        robot_states = np.concatenate(
            [self.pos, self.vel, self.theta[..., None], np.full((B, N, 1), cfg.robot_radius)],
            axis=-1,
        )
        obstacle_states = np.concatenate([opos, ovel, orad[..., None]], axis=-1)
        return build_local_observation(
            robot_states,
            self.arrived & self.parked_visible,
            self.active,
            obstacle_states,
            np.ones(orad.shape, dtype=bool),
            self.targets,
            self.claimed_by >= 0,
            cfg.v_pref,
            self.t / cfg.max_steps,
            cfg.detection_range,
            cfg.comm_range,
            robot_intent=self.intent,
            last_turn=self.last_turn / cfg.max_turn,
        )

    # ---- step ------------------------------------------------------------------------------
    def step(self, speed, heading_change, target_index) -> StepResult:
        """Advance every running env by dt.

        speed (B, N) [m/s], clipped to [0, v_pref]; heading_change (B, N) [rad], clipped to
        [-max_turn, max_turn]; target_index (B, N) int, the target each robot goes for (used by
        the reward's goal distances).  Robots that are not active hold still.
        """
        cfg, rw = self.config, self.config.reward
        B, N, T = self.num_envs, self.num_robots, self.num_targets
        r = cfg.robot_radius
        run = self.running.copy()
        act = self.active & run[:, None]
        speed = np.clip(np.asarray(speed, dtype=np.float64), 0.0, cfg.v_pref) * act
        turn = np.clip(np.asarray(heading_change, dtype=np.float64), -cfg.max_turn, cfg.max_turn)
        turn = turn * act
        tidx = np.clip(np.asarray(target_index, dtype=np.int64), 0, T - 1)
        self.selected = np.where(act, tidx, self.selected)
        previous_intent = self.intent
        self.intent = np.where(act, tidx, self.intent)

        # kinematics (unicycle; holonomic = unbounded turn)
        prev_pos = self.pos.copy()
        self.theta = np.mod(self.theta + turn + np.pi, 2 * np.pi) - np.pi
        heading = np.stack([np.cos(self.theta), np.sin(self.theta)], axis=-1)
        self.vel = speed[..., None] * heading
        self.pos = self.pos + self.vel * cfg.dt
        self.t = self.t + run
        opos, ovel, orad = self.obstacle_state()

        # claims: a robot closer than d_min to a free target claims it; per target the nearest
        # candidate wins, per robot the nearest won target counts
        d_rt = np.linalg.norm(self.pos[:, :, None, :] - self.targets[:, None, :, :], axis=-1)
        cand = act[:, :, None] & (self.claimed_by < 0)[:, None, :] & (d_rt < cfg.d_min)
        d_cand = np.where(cand, d_rt, np.inf)
        winner = np.argmin(d_cand, axis=1)  # (B, T)
        won = np.isfinite(d_cand.min(axis=1))
        robot_ids = np.arange(N)[None, :, None]
        wins = (robot_ids == winner[:, None, :]) & won[:, None, :]  # (B, N, T)
        d_won = np.where(wins, d_rt, np.inf)
        claim_t = np.argmin(d_won, axis=2)  # (B, N)
        new_arr = np.isfinite(d_won.min(axis=2))
        grabbed = new_arr[:, :, None] & (claim_t[:, :, None] == np.arange(T)[None, None, :])
        claimed_now = grabbed.any(axis=1)
        self.claimed_by = np.where(claimed_now, np.argmax(grabbed, axis=1), self.claimed_by)
        self.robot_claim = np.where(new_arr, claim_t, self.robot_claim)

        # collisions (strict: d < 2 r_r, d < r_r + r_o) of robots active this step with robots
        # still in the arena (active or parked at a target) and with obstacles
        present = act | (self.arrived & self.parked_visible)
        not_self = ~np.eye(N, dtype=bool)[None]
        d_rr = np.linalg.norm(self.pos[:, :, None, :] - self.pos[:, None, :, :], axis=-1)
        other = not_self & present[:, None, :]
        hit_rr = act[:, :, None] & other & (d_rr < 2 * r)
        d_ro = np.linalg.norm(self.pos[:, :, None, :] - opos[:, None, :, :], axis=-1)
        hit_ro = act[:, :, None] & (d_ro < r + orad[:, None, :])
        coll = hit_rr.any(axis=2) | hit_ro.any(axis=2)
        if rw.discomfort_horizon > 0:  # the gap at the closest approach ahead
            d_rr = closest_approach(self.pos[:, None, :, :] - self.pos[:, :, None, :],
                                    self.vel[:, None, :, :] - self.vel[:, :, None, :],
                                    rw.discomfort_horizon)
            d_ro = closest_approach(opos[:, None, :, :] - self.pos[:, :, None, :],
                                    ovel[:, None, :, :] - self.vel[:, :, None, :],
                                    rw.discomfort_horizon)
        gap = np.minimum(
            np.where(other, d_rr - 2 * r, np.inf).min(axis=2, initial=np.inf),
            (d_ro - r - orad[:, None, :]).min(axis=2, initial=np.inf),
        )

        # reward, Eq. 11-12, in one pass.  Goal distances use each robot's claimed target once it
        # has one, else its selected target; both ends of the progress use the same targets.
        goal = np.where(self.arrived | new_arr, self.robot_claim, self.selected)
        goal_pos = np.take_along_axis(self.targets, goal[..., None], axis=1)
        d_now = np.linalg.norm(self.pos - goal_pos, axis=-1)
        if rw.target_switch == "charged":
            d_prev = self._distance_to_previous_goal(prev_pos, previous_intent)
        else:
            d_prev = np.linalg.norm(prev_pos - goal_pos, axis=-1)
        if rw.progress == "own":
            progress = d_prev - d_now
        else:
            progress = (d_prev.mean(axis=1) - d_now.mean(axis=1))[:, None]
        shaping = (-rw.distance_coef * d_now.sum(axis=1))[:, None] + rw.progress_coef * progress
        t_frac = self.t / cfg.max_steps
        r_env = np.where(new_arr, rw.arrival - rw.alpha * t_frac[:, None], shaping)
        discomfort = np.where(gap < rw.discomfort_dist,
                              rw.discomfort_coef * (gap - rw.discomfort_dist), 0.0)
        r_col = np.where(coll, rw.collision, discomfort)
        reward = np.where(act, r_env + r_col, 0.0)
        if rw.turn_reversal > 0:
            reversal = np.maximum(-turn * self.last_turn, 0.0) / cfg.max_turn**2
            reward = reward - rw.turn_reversal * reversal  # 0 where not acting: turn is 0
        self.last_turn = np.where(act, turn, self.last_turn)

        # flags and episode ends
        self.arrival_step = np.where(new_arr, self.t[:, None], self.arrival_step)
        self.arrived |= new_arr
        self.collided |= coll
        self.active = self.active & ~new_arr & ~coll
        self.robot_return += reward
        self.ep_collision |= coll.any(axis=1)
        parked = self.arrived[:, None, :] & ~new_arr[:, None, :]
        self.ep_collision_kinds |= np.stack([
            (hit_rr & ~parked).any(axis=(1, 2)), (hit_rr & parked).any(axis=(1, 2)),
            hit_ro.any(axis=(1, 2))], axis=1)
        ended_by_collision = self.ep_collision if cfg.collision_ends_episode else np.zeros(B, bool)
        all_done = ~self.active.any(axis=1)
        at_limit = self.t >= cfg.max_steps
        episode_done = run & (ended_by_collision | all_done | at_limit)
        truncated = episode_done & at_limit & ~ended_by_collision & ~all_done
        success = episode_done & self.arrived.all(axis=1) & ~self.ep_collision
        collision = episode_done & self.ep_collision
        timeout = episode_done & ~success & ~collision
        robot_done = act & (~self.active | episode_done[:, None])
        # What the robots see at the end of the step, before the episode's end deactivates
        # them: a robot cut off by the step limit is bootstrapped on this (V(s_T) must see
        # the neighbours and links it really has, not an emptied scene).
        final_obs = self.observe()
        self.active &= ~episode_done[:, None]
        self.running &= ~episode_done
        self.outcome = np.where(success, 1, np.where(collision, 2, np.where(timeout, 3,
                                                                             self.outcome)))

        arrival_time = np.where(self.arrival_step >= 0, self.arrival_step * cfg.dt, np.nan)
        claim_pos = np.take_along_axis(self.targets, np.maximum(self.robot_claim, 0)[..., None],
                                       axis=1)
        straight = np.linalg.norm(claim_pos - self.start, axis=-1) / cfg.v_pref
        extra_time = np.where(success, np.mean(arrival_time - straight, axis=1), np.nan)

        obs = self.observe() if episode_done.any() else final_obs
        result = StepResult(
            obs=obs,
            reward=reward.astype(np.float32),
            robot_done=robot_done,
            episode_done=episode_done,
            truncated=truncated,
            final_obs=final_obs,
            arrived=new_arr,
            collided=coll,
            claimed=claimed_now,
            claimed_by=self.claimed_by.copy(),
            success=success,
            collision=collision,
            timeout=timeout,
            episode_id=self.episode_id.copy(),
            episode_steps=self.t.copy(),
            episode_reward=self.robot_return.mean(axis=1),
            arrival_time=arrival_time,
            extra_time=extra_time,
            robot_return=self.robot_return.copy(),
            collision_kinds=self.ep_collision_kinds.copy(),
        )
        if self.auto_reset and episode_done.any():
            envs = np.flatnonzero(episode_done)
            self._load(envs, self._take_ids(len(envs)))
            result.obs = self.observe()
        return result

    def random_actions(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray]:
        """Uniform random actions within the bounds (for tests and benchmarks)."""
        shape = (self.num_envs, self.num_robots)
        cfg = self.config
        return (
            rng.uniform(0, cfg.v_pref, shape),
            rng.uniform(-cfg.max_turn, cfg.max_turn, shape),
            rng.integers(0, self.num_targets, shape),
        )
