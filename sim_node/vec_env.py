"""A Stable-Baselines3 `VecEnv` over the PettingZoo env: one slot per robot, one shared policy.

Why: SB3 (and libraries built like it) train one policy on a vector of single-agent envs; a
team of robots with one shared policy (parameter sharing, as HRMR-Navi itself) is that vector
with one slot per robot.  The observation is the flat one (`FlatSpaces`), the action the Box
[speed, heading_change, target].  A robot that arrives or collides reports `done` with its
`terminal_observation` (SB3 then bootstraps a truncated step from it); until the team's episode
ends its slot yields zero observations, zero rewards and `done` every step (one-step padding
episodes whose actions are ignored), and then every slot starts the next episode together.
`infos[i]["episode"]` carries SB3's {"r", "l"} (robot return and length) when robot i is done.

    from stable_baselines3 import PPO
    model = PPO("MlpPolicy", RobotTeamVecEnv(make_parallel_env(num_robots=3, flat=True)))
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from sim_node.parallel_env import FlatSpaces


class RobotTeamVecEnv(VecEnv):
    def __init__(self, env: FlatSpaces, seed: int = 0):
        if not isinstance(env, FlatSpaces):
            raise TypeError("RobotTeamVecEnv needs make_parallel_env(..., flat=True)")
        self.team = env
        self.agents = list(env.possible_agents)
        first = self.agents[0]
        super().__init__(len(self.agents), env.observation_space(first), env.action_space(first))
        self._seed = seed
        self._episode = 0
        self._actions = None
        self._live: set[str] = set()
        self._returns = np.zeros(self.num_envs)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)

    def _start(self) -> np.ndarray:
        obs, _ = self.team.reset(seed=self._seed + self._episode)
        self._episode += 1
        self._live = set(self.team.agents)
        self._returns[:] = 0.0
        self._lengths[:] = 0
        return np.stack([obs[a] for a in self.agents])

    def reset(self) -> np.ndarray:
        self._episode = 0
        return self._start()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        live = [a for a in self.agents if a in self._live]
        obs, rewards, terminated, truncated, _ = self.team.step(
            {a: self._actions[self.agents.index(a)] for a in live})
        out_obs = np.zeros((self.num_envs, *self.observation_space.shape), np.float32)
        out_rew = np.zeros(self.num_envs, np.float32)
        dones = np.ones(self.num_envs, dtype=bool)  # a padded slot is done every step
        infos: list[dict] = [{} for _ in self.agents]
        for i, agent in enumerate(self.agents):
            if agent not in live:
                continue
            out_obs[i], out_rew[i] = obs[agent], rewards[agent]
            self._returns[i] += rewards[agent]
            self._lengths[i] += 1
            dones[i] = terminated[agent] or truncated[agent]
            if dones[i]:
                infos[i] = {"terminal_observation": obs[agent],
                            "TimeLimit.truncated": bool(truncated[agent]),
                            "episode": {"r": float(self._returns[i]), "l": int(self._lengths[i])}}
                self._live.discard(agent)
        if not self.team.agents:  # the team's episode is over: every slot starts the next
            fresh = self._start()
            for i in range(self.num_envs):
                out_obs[i] = fresh[i]
        return out_obs, out_rew, dones, infos

    def close(self) -> None:
        self.team.close()

    # SB3's VecEnv interface for attribute access and seeding: one env behind every slot
    def get_attr(self, attr_name, indices=None):
        return [getattr(self.team, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.team, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        result = getattr(self.team, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def seed(self, seed: int | None = None):
        self._seed = 0 if seed is None else int(seed)
        return [self._seed] * self.num_envs

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)
