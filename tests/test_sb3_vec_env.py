"""Issue 14: a standard library's PPO (Stable-Baselines3) trains through the PettingZoo
interface, one shared policy over the robots (`sim_node.vec_env.RobotTeamVecEnv`)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_node.parallel_env import make_parallel_env
from sim_node.vec_env import RobotTeamVecEnv


def _team(n: int = 3, m: int = 2) -> RobotTeamVecEnv:
    return RobotTeamVecEnv(make_parallel_env(num_robots=n, num_obstacles=m, max_steps=40,
                                             flat=True), seed=5)


def test_slots_follow_the_robots_and_the_team_restarts_together():
    venv = _team()
    obs = venv.reset()
    assert obs.shape == (3, *venv.observation_space.shape) and np.isfinite(obs).all()
    venv.action_space.seed(0)
    gone: set[int] = set()
    for _ in range(200):
        actions = np.stack([venv.action_space.sample() for _ in range(3)])
        obs, rewards, dones, infos = venv.step(actions)
        for i in gone:  # a robot that left: padding, done, no reward, until the team restarts
            assert dones[i] and rewards[i] == 0.0 and not infos[i]
        for i in np.flatnonzero(dones):
            if i not in gone and infos[i]:
                assert infos[i]["terminal_observation"].shape == venv.observation_space.shape
                assert infos[i]["episode"]["l"] >= 1
                gone.add(int(i))
        if len(gone) == 3:  # the episode is over: every slot has the next one's observation
            assert np.abs(obs).sum(axis=1).min() > 0
            break
    else:
        pytest.fail("no team episode ended in 200 steps of a 40-step scenario")


def test_wrong_env_is_a_clear_error():
    with pytest.raises(TypeError, match="flat=True"):
        RobotTeamVecEnv(make_parallel_env(num_robots=2))


@pytest.mark.parametrize("n,m", [(1, 0), (3, 2)])
def test_sb3_ppo_trains_a_few_updates_through_pettingzoo(n, m, tmp_path):
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecCheckNan

    torch.set_num_threads(1)
    venv = VecCheckNan(_team(n, m), raise_exception=True)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=0,
                policy_kwargs={"net_arch": [32, 32]}, device="cpu")
    model.set_logger(configure(str(tmp_path), []))  # not a fresh /tmp/SB3-<date> per run
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=3 * 64 * n)
    assert model.num_timesteps >= 3 * 64 * n
    assert model._n_updates == 3 * 2  # three rollouts, two epochs each
    for key in ("train/value_loss", "train/approx_kl", "train/entropy_loss"):
        assert np.isfinite(model.logger.name_to_value[key]), key
    after = list(model.policy.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (n, 3)
