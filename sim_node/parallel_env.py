"""A PettingZoo `ParallelEnv` over one episode of the batched core (agents robot_0..).

Observation per agent: a dict of the robot's rows of LocalObservation (own frame, padded,
masks as 0/1 int8).  Action per agent: {"move": [speed, heading_change], "target": int}
(a flat [speed, heading_change, target] sequence is accepted too).  A robot leaves `agents`
when it arrives, collides, or the episode ends; `terminated` unless the step limit ended it.
`state()` is the global state, in `state_space`.  `make_parallel_env(..., flat=True)` gives
Box spaces only (flattened observation, [speed, heading_change, target] action), for
libraries that take no Dict spaces (SB3-style, CleanRL's MAPPO).
"""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sim_node.config import ScenarioConfig
from sim_node.env import BatchedNavEnv
from sim_node.observation import EGO_DIM, OBST_DIM, ROBOT_DIM, TARGET_DIM


def make_parallel_env(config: ScenarioConfig | None = None, flat: bool = False,
                      **params) -> ParallelEnv:
    """`make_parallel_env(num_robots=3, scenario="hybrid", ...)`: keyword arguments are
    ScenarioConfig parameters (strict), applied over `config` or the named scenario; `flat`:
    Box observation and action spaces (`FlatSpaces`)."""
    if config is None:
        config = ScenarioConfig.from_dict(params)
    elif params:
        config = ScenarioConfig.from_dict(params, base=config)
    env = HrmrParallelEnv(config)
    return FlatSpaces(env) if flat else env


class _SharedSpaces(ParallelEnv):
    """Every agent has the same observation and action space: one object each."""

    _obs_space: spaces.Space
    _act_space: spaces.Space

    @functools.cache  # noqa: B019 - one space object per agent, as required
    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space


class HrmrParallelEnv(_SharedSpaces):
    metadata = {"name": "hrmr_navi_v0", "render_modes": []}

    def __init__(self, config: ScenarioConfig, seed: int = 0):
        self.config = config
        self.render_mode = None
        N, T = config.num_robots, config.n_targets
        n_obst = config.n_obstacles + config.num_static_obstacles
        self.possible_agents = [f"robot_{i}" for i in range(N)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._env = BatchedNavEnv(config, 1, seed, auto_reset=False)
        self._obs = None
        f32 = np.float32
        self._obs_space = spaces.Dict(
            {
                "ego": spaces.Box(-np.inf, np.inf, (EGO_DIM,), f32),
                "robots": spaces.Box(-np.inf, np.inf, (max(N - 1, 0), ROBOT_DIM), f32),
                "robots_mask": _mask_space(max(N - 1, 0)),
                "obstacles": spaces.Box(-np.inf, np.inf, (n_obst, OBST_DIM), f32),
                "obstacles_mask": _mask_space(n_obst),
                "targets": spaces.Box(-np.inf, np.inf, (T, TARGET_DIM), f32),
                "comm_mask": _mask_space(N),
            }
        )
        n_state = 5 * N + 5 * config.n_obstacles + 5 * config.num_static_obstacles
        self.state_space = spaces.Box(-np.inf, np.inf, (n_state,), f32)
        self._act_space = spaces.Dict(
            {
                "move": spaces.Box(
                    np.array([0.0, -config.max_turn], f32),
                    np.array([config.v_pref, config.max_turn], f32),
                    dtype=f32,
                ),
                "target": spaces.Discrete(T),
            }
        )

    def _agent_obs(self, agent: str) -> dict:
        i, o = self._index[agent], self._obs
        return {
            "ego": o.ego[0, i],
            "robots": o.robots[0, i],
            "robots_mask": o.robots_mask[0, i].astype(np.int8),
            "obstacles": o.obstacles[0, i],
            "obstacles_mask": o.obstacles_mask[0, i].astype(np.int8),
            "targets": o.targets[0, i],
            "comm_mask": o.comm_mask[0, i].astype(np.int8),
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        self._obs = self._env.reset(seed)
        self.agents = list(self.possible_agents)
        obs = {a: self._agent_obs(a) for a in self.agents}
        infos = {a: {"episode_id": int(self._env.episode_id[0])} for a in self.agents}
        return obs, infos

    def step(self, actions: dict):
        N = self.config.num_robots
        speed, turn = np.zeros((1, N)), np.zeros((1, N))
        target = self._env.selected.copy()
        for agent, action in actions.items():
            i = self._index[agent]
            if isinstance(action, dict):
                move, tgt = np.asarray(action["move"], dtype=np.float64), action["target"]
            else:
                flat = np.asarray(action, dtype=np.float64)
                move, tgt = flat[:2], flat[2]
            speed[0, i], turn[0, i], target[0, i] = move[0], move[1], int(tgt)
        live = list(self.agents)
        result = self._env.step(speed, turn, target)
        self._obs = result.obs
        obs = {a: self._agent_obs(a) for a in live}
        rewards = {a: float(result.reward[0, self._index[a]]) for a in live}
        done = {a: bool(result.robot_done[0, self._index[a]]) for a in live}
        trunc = bool(result.truncated[0])
        truncated = {a: done[a] and trunc for a in live}
        terminated = {a: done[a] and not trunc for a in live}
        infos: dict = {a: {} for a in live}
        if result.episode_done[0]:
            record = result.records()[0]
            for a in live:
                infos[a]["episode"] = record
        self.agents = [a for a in live if not done[a]]
        return obs, rewards, terminated, truncated, infos

    def render(self):
        return None

    def close(self):
        pass

    def state(self) -> np.ndarray:
        """Global state: robot [px, py, vx, vy, theta] rows then obstacle [px, py, vx, vy, r]."""
        ws = self._env.world_state()
        robots = np.concatenate(
            [ws["robot_pos"][0], ws["robot_vel"][0], ws["robot_theta"][0][:, None]], axis=1)
        obstacles = np.concatenate(
            [ws["obstacle_pos"][0], ws["obstacle_vel"][0], ws["obstacle_radius"][0][:, None]],
            axis=1)
        return np.concatenate([robots.ravel(), obstacles.ravel()]).astype(np.float32)


class FlatSpaces(_SharedSpaces):
    """The same env with Box spaces: each agent's observation flattened in the order of its
    Dict space (`gymnasium.spaces.flatten`), and its action a Box [speed, heading_change,
    target] whose last entry is rounded to the nearest target index."""

    metadata = HrmrParallelEnv.metadata

    def __init__(self, env: HrmrParallelEnv):
        self.env = env
        self.possible_agents = env.possible_agents
        self.render_mode = None
        self.state_space = env.state_space
        config = env.config
        self._dict_obs = env.observation_space(env.possible_agents[0])
        self._obs_space = spaces.flatten_space(self._dict_obs)
        n_targets = config.n_targets
        self._act_space = spaces.Box(
            np.array([0.0, -config.max_turn, 0.0], np.float32),
            np.array([config.v_pref, config.max_turn, max(n_targets - 1, 0)], np.float32),
            dtype=np.float32)

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def _flat(self, obs: dict) -> dict:
        return {a: spaces.flatten(self._dict_obs, o).astype(np.float32) for a, o in obs.items()}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed, options)
        return self._flat(obs), infos

    def step(self, actions: dict):
        high = self._act_space.high
        moves = {}
        for agent, action in actions.items():
            a = np.clip(np.asarray(action, dtype=np.float64), self._act_space.low, high)
            moves[agent] = {"move": a[:2], "target": int(np.rint(a[2]))}
        obs, rewards, terminated, truncated, infos = self.env.step(moves)
        return self._flat(obs), rewards, terminated, truncated, infos

    def state(self) -> np.ndarray:
        return self.env.state()

    def render(self):
        return None

    def close(self):
        self.env.close()


def _mask_space(size: int):
    """0/1 flags of `size` rows as int8; a Box, because gymnasium's MultiBinary refuses size 0
    (one robot observes no other robot; a scenario may have no obstacles)."""
    from gymnasium import spaces

    return spaces.Box(0, 1, (size,), np.int8)
