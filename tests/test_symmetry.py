"""policies.symmetry: the mirrored observation is the observation of the mirrored world."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.model import TorchObs, to_env_action
from policies.symmetry import mirror_observation, mirror_raw
from sim_node.config import ScenarioConfig
from sim_node.env import BatchedNavEnv
from sim_node.observation import build_local_observation


def _observation(env, cfg, sign: float) -> TorchObs:
    """The env's observation, of its world as it is (sign 1) or mirrored across the x axis
    (sign -1: every y, every y velocity, every heading and heading change negated)."""
    flip = np.array([1.0, sign])
    opos, ovel, orad = env.obstacle_state()
    robots = np.concatenate([env.pos * flip, env.vel * flip, sign * env.theta[..., None],
                             np.full(env.theta.shape + (1,), cfg.robot_radius)], -1)
    obstacles = np.concatenate([opos * flip, ovel * flip, orad[..., None]], -1)
    return TorchObs.from_numpy(build_local_observation(
        robots, env.arrived & env.parked_visible, env.active, obstacles,
        np.ones(orad.shape, dtype=bool), env.targets * flip, env.claimed_by >= 0, cfg.v_pref,
        env.t / cfg.max_steps, cfg.detection_range, cfg.comm_range, robot_intent=env.intent,
        last_turn=sign * env.last_turn / cfg.max_turn))


def test_the_mirrored_observation_is_that_of_the_mirrored_world():
    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=12, num_obstacles=10)
    env = BatchedNavEnv(cfg, 2, seed=1)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(15):  # robots turned, some parked or collided, intents and last turns set
        env.step(rng.uniform(0, cfg.v_pref, (2, 12)), rng.uniform(-1, 1, (2, 12)),
                 rng.integers(0, 12, (2, 12)))
    plain, mirrored = _observation(env, cfg, 1.0), _observation(env, cfg, -1.0)
    assert torch.equal(plain.ego, TorchObs.from_numpy(env.observe()).ego)
    got = mirror_observation(plain)
    for name in ("ego", "robots", "obstacles", "targets"):
        assert torch.allclose(getattr(got, name), getattr(mirrored, name), atol=1e-6), name
        assert not torch.equal(getattr(got, name), getattr(plain, name)), name
    for name in ("robots_mask", "obstacles_mask", "targets_mask", "active", "comm_mask"):
        assert torch.equal(getattr(got, name), getattr(mirrored, name)), name
    twice = mirror_observation(got)
    assert torch.equal(twice.robots, plain.robots) and torch.equal(twice.ego, plain.ego)


def test_the_mirrored_command_keeps_the_speed_and_turns_the_other_way():
    raw = torch.tensor([[0.3, -1.2], [2.0, 0.7]])
    speed, turn = to_env_action(raw, torch.full((2,), 0.2), 1.0)
    m_speed, m_turn = to_env_action(mirror_raw(raw), torch.full((2,), 0.2), 1.0)
    assert torch.equal(m_speed, speed) and torch.allclose(m_turn, -turn)


def _env_steps(steps: int = 6):
    """(steps * 2) env-steps of a 12-robot scalability env, flattened, as the update holds
    them, with random labels on a third of the robot-steps (none in the first two)."""
    from policies.meppo import stack_obs

    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=12, num_obstacles=10)
    env = BatchedNavEnv(cfg, 2, seed=2)
    obs = env.reset(seed=2)
    rng = np.random.default_rng(3)
    stored = []
    for _ in range(steps):
        stored.append(TorchObs.from_numpy(obs))
        obs = env.step(rng.uniform(0, cfg.v_pref, (2, 12)), rng.uniform(-1, 1, (2, 12)),
                       rng.integers(0, 12, (2, 12))).obs
    flat = stack_obs(stored).map(lambda x: x.reshape(-1, *x.shape[2:]))
    generator = torch.Generator().manual_seed(4)
    labels = torch.randn((steps * 2, 12, 2), generator=generator)
    taught = torch.rand((steps * 2, 12), generator=generator) < 0.33
    taught[:2] = False
    return flat, labels, taught & flat.active, flat.active.clone()


def test_the_mirrored_teacher_term_is_the_plain_term_of_the_mirrored_steps():
    """Run forward on the labelled env-steps only, it equals the plain term over every env-step
    of the chunk, mirrored: the same sum on the same scale."""
    from policies.config import ModelConfig
    from policies.meppo import mirrored_teacher_loss, teacher_loss
    from policies.model import HRMRNavi, batched_forward

    torch.manual_seed(0)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()
    obs, labels, taught, valid = _env_steps()
    idx = torch.tensor([0, 1, 5, 7, 9, 10])
    with torch.no_grad():
        got = mirrored_teacher_loss(model, obs, idx, labels, taught, valid, "raw")
        mean = batched_forward(model, mirror_observation(obs.map(lambda x: x[idx])),
                               deterministic=True).mean
        want = teacher_loss(mean, mirror_raw(labels[idx]), taught[idx], valid[idx], "raw")
        unmirrored = teacher_loss(batched_forward(model, obs.map(lambda x: x[idx])).mean,
                                  labels[idx], taught[idx], valid[idx], "raw")
        nothing = mirrored_teacher_loss(model, obs, torch.tensor([0, 1]), labels, taught, valid,
                                        "raw")
    assert float(got) == pytest.approx(float(want), rel=1e-5) and float(want) > 0.0
    assert float(got) != pytest.approx(float(unmirrored), rel=1e-3)  # the network is not symmetric
    assert float(nothing) == 0.0


def test_the_update_with_the_mirrored_term_moves_the_weights_otherwise_and_is_refused_alone():
    from policies.config import MEPPOConfig, ModelConfig
    from policies.meppo import Rollout, update
    from policies.model import HRMRNavi, batched_forward

    obs, labels, taught, valid = _env_steps()
    shape = (6, 2, 12)
    results = {}
    for mirror in (False, True):
        torch.manual_seed(0)
        model = HRMRNavi(ModelConfig(hidden=16)).eval()
        with torch.no_grad():
            out = batched_forward(model, obs, generator=torch.Generator().manual_seed(0))
        rollout = Rollout(
            obs=obs.map(lambda x: x.reshape(*shape[:2], *x.shape[1:])),
            raw=out.raw.reshape(*shape, 2), target=out.target.reshape(shape),
            log_prob=out.log_prob.reshape(shape), value=out.value.reshape(shape),
            entropy=out.entropy.reshape(shape), reward=torch.zeros(shape),
            done=torch.zeros(shape, dtype=torch.bool), valid=valid.reshape(shape),
            last_value=torch.zeros(2, 12), teacher_raw=labels.reshape(*shape, 2),
            teacher_mask=taught.reshape(shape))
        cfg = MEPPOConfig(epochs=1, minibatches=1, teacher_weight=4.0, teacher_mirror=mirror)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        stats = update(model, opt, rollout, cfg, alpha=0.01,
                       generator=torch.Generator().manual_seed(0))
        results[mirror] = (stats["teacher"], torch.cat([p.flatten() for p in model.parameters()]))
    assert results[True][0] > 0.0 and results[True][0] != pytest.approx(results[False][0])
    assert not torch.equal(results[True][1], results[False][1])
    with pytest.raises(ValueError, match="teacher_mirror needs teacher_weight"):
        MEPPOConfig(teacher_mirror=True)
