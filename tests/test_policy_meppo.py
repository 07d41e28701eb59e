"""MEPPO math against hand computations, and one real update step on a tiny batch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policies.config import MEPPOConfig, ModelConfig
from policies.meppo import (
    Rollout,
    augment_rewards,
    compute_gae,
    ppo_loss,
    sample_weights,
    stack_obs,
    update,
    update_log_alpha,
)
from policies.model import HRMRNavi, TorchObs
from policies.synthetic import random_observation

torch.set_num_threads(1)


def test_gae_by_hand():
    rewards = torch.tensor([1.0, 0.0, 2.0])
    values = torch.tensor([0.5, 0.2, 0.1])
    dones = torch.tensor([False, True, False])
    adv, ret = compute_gae(rewards, values, dones, torch.tensor(0.3), gamma=0.9, lam=0.5)
    # t2: 2 + .9*.3 - .1 = 2.17; t1 (done): 0 - .2; t0: 1 + .9*.2 - .5 + .9*.5*(-.2) = .59
    torch.testing.assert_close(adv, torch.tensor([0.59, -0.2, 2.17]))
    torch.testing.assert_close(ret, torch.tensor([1.09, 0.0, 2.27]))


def test_gae_lambda_one_is_discounted_return():
    rewards = torch.tensor([[1.0], [1.0], [1.0]])
    values = torch.zeros(3, 1)
    dones = torch.zeros(3, 1, dtype=torch.bool)
    _, ret = compute_gae(rewards, values, dones, torch.tensor([10.0]), gamma=0.5, lam=1.0)
    torch.testing.assert_close(ret[:, 0], torch.tensor([1.75 + 1.25, 1.5 + 2.5, 1.0 + 5.0]))


def test_reward_augmentation():
    r = torch.tensor([1.0, -0.5])
    h = torch.tensor([2.0, 3.0])
    torch.testing.assert_close(augment_rewards(r, h, 0.1, "meppo"), torch.tensor([1.2, -0.2]))
    torch.testing.assert_close(augment_rewards(r, h, 0.1, "ppo2"), r)


def test_centred_entropy_bonus_is_no_living_cost():
    r = torch.zeros(4)
    h = torch.tensor([-4.0, -2.0, -3.0, 100.0])
    valid = torch.tensor([True, True, True, False])
    out = augment_rewards(r, h, 0.1, "meppo", valid)
    assert float(out[valid].sum()) == pytest.approx(0.0, abs=1e-6)  # no constant part left
    torch.testing.assert_close(out[:3], torch.tensor([-0.1, 0.1, 0.0]))  # the ordering stays


def test_loss_by_hand():
    new = torch.tensor([0.0, math.log(1.5), math.log(0.5), 5.0])
    old = torch.zeros(4)
    adv = torch.tensor([1.0, 2.0, -1.0, 7.0])
    ret = torch.tensor([0.0, 0.0, 1.0, 0.0])
    val = torch.tensor([1.0, 0.0, 0.0, 9.0])
    ent = torch.tensor([1.0, 2.0, 3.0, 100.0])
    valid = torch.tensor([True, True, True, False])  # the 4th must not count
    parts = ppo_loss(new, old, adv, ret, val, ent, valid, clip=0.2, value_coef=0.5, alpha=0.1)
    # surrogates: min(1, 1.2) = 1; min(3, 2.4) = 2.4; min(-0.5, -0.8) = -0.8
    policy = (1.0 + 2.4 - 0.8) / 3
    assert float(parts["policy"]) == pytest.approx(policy, abs=1e-6)
    assert float(parts["value"]) == pytest.approx(2 / 3, abs=1e-6)
    assert float(parts["entropy"]) == pytest.approx(2.0, abs=1e-6)
    assert float(parts["loss"]) == pytest.approx(-(policy + 0.1 * 2.0) + 0.5 * 2 / 3, abs=1e-6)
    assert float(parts["clip_frac"]) == pytest.approx(2 / 3, abs=1e-6)


def test_auto_alpha_moves_towards_target():
    assert update_log_alpha(0.0, entropy=1.0, target=-2.0, lr=0.1) < 0.0
    assert update_log_alpha(0.0, entropy=-3.0, target=-2.0, lr=0.1) > 0.0
    assert update_log_alpha(0.0, entropy=-2.0, target=-2.0, lr=0.1) == 0.0


def _tiny_rollout(model, t_len=4, b=2, n=3, valid=None) -> Rollout:
    from policies.model import batched_forward

    rng = np.random.default_rng(0)
    steps = [TorchObs.from_numpy(random_observation(rng, b, n, 2)) for _ in range(t_len)]
    obs = stack_obs(steps)
    with torch.no_grad():
        out = batched_forward(model, obs.map(lambda x: x.reshape(t_len * b, *x.shape[2:])))
    shape = (t_len, b, n)
    return Rollout(
        obs=obs,
        raw=out.raw.reshape(*shape, 2),
        target=out.target.reshape(shape),
        log_prob=out.log_prob.reshape(shape),
        value=out.value.reshape(shape),
        entropy=out.entropy.reshape(shape),
        reward=torch.randn(shape, generator=torch.Generator().manual_seed(1)),
        done=torch.zeros(shape, dtype=torch.bool),
        valid=torch.ones(shape, dtype=torch.bool) if valid is None else valid,
        last_value=torch.zeros(b, n),
    )


@pytest.mark.parametrize("algo", ["meppo", "ppo2"])
def test_update_on_tiny_batch_runs_finite(algo):
    torch.manual_seed(0)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()
    rollout = _tiny_rollout(model)
    cfg = MEPPOConfig(algo=algo, epochs=2, minibatches=2)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    stats = update(model, opt, rollout, cfg, alpha=0.01, generator=torch.Generator().manual_seed(0))
    for key in ("loss", "policy", "value", "entropy", "approx_kl", "reward_ex"):
        assert math.isfinite(stats[key])


@pytest.mark.parametrize("near_weight", [0.0, 3.0])
def test_chunked_update_is_the_same_update(near_weight):
    """Accumulating a minibatch's gradient over chunks (each weighted by its share of the
    valid entries) must give the parameters and loss parts of the one-pass update, also when
    the chunks hold different numbers of valid robots and one chunk holds none."""
    t_len, b, n = 6, 2, 3
    valid = torch.ones(t_len, b, n, dtype=torch.bool)
    valid[:, :, 2] = torch.rand(t_len, b, generator=torch.Generator().manual_seed(3)) > 0.5
    valid[2:4] = False  # whole env-steps with no valid robot
    results = []
    for chunk in (0, 1, 2, 5):
        torch.manual_seed(0)
        model = HRMRNavi(ModelConfig(hidden=16)).eval()
        rollout = _tiny_rollout(model, t_len, b, n, valid)
        cfg = MEPPOConfig(epochs=2, minibatches=2, near_obstacle_weight=near_weight)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
        stats = update(model, opt, rollout, cfg, alpha=0.01,
                       generator=torch.Generator().manual_seed(0), chunk=chunk)
        params = torch.cat([p.detach().flatten() for p in model.parameters()])
        results.append((chunk, params, stats))
    _, whole, whole_stats = results[0]
    for chunk, params, stats in results[1:]:
        assert torch.allclose(params, whole, atol=1e-6), f"chunk {chunk} changed the update"
        for key in ("loss", "policy", "value", "entropy", "clip_frac", "approx_kl"):
            assert stats[key] == pytest.approx(whole_stats[key], abs=1e-6), (chunk, key)


def _one_robot_obs(gaps: list[float], mask: list[bool]) -> TorchObs:
    """Four robots (B = 1), each with one observed obstacle of radius 0.05 at the given surface
    gap (robot radius 0.1), masked as given."""
    rng = np.random.default_rng(0)
    obs = TorchObs.from_numpy(random_observation(rng, 1, len(gaps), 1))
    obs.obstacles[0, :, 0, 4] = 0.05
    obs.obstacles[0, :, 0, 5] = torch.tensor(gaps) + 0.05 + 0.1
    obs.obstacles_mask[0, :, 0] = torch.tensor(mask)
    obs.ego[0, :, 2] = 0.1
    return obs


def test_sample_weights_count_near_obstacle_steps_more():
    obs = _one_robot_obs([0.05, 0.19, 0.25, 0.05], [True, True, True, False])
    valid = torch.tensor([[True, True, True, True]])
    cfg = MEPPOConfig(near_obstacle_weight=3.0, near_obstacle_gap=0.2)
    # near, near, far, padded row (no obstacle) -> 4, 4, 1, 1
    assert sample_weights(obs, valid, cfg).tolist() == [[4.0, 4.0, 1.0, 1.0]]
    valid[0, 0] = False  # an invalid step weighs nothing, near or not
    assert sample_weights(obs, valid, cfg).tolist() == [[0.0, 4.0, 1.0, 1.0]]
    plain = sample_weights(obs, valid, MEPPOConfig())
    torch.testing.assert_close(plain, valid.float())


def test_weighted_loss_counts_a_step_as_its_weight():
    """A step of weight 2 counts like the same step twice."""
    new = torch.tensor([0.0, math.log(1.5), math.log(0.5)])
    adv = torch.tensor([1.0, 2.0, -1.0])
    ret, val, ent = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0]), torch.ones(3)
    weighted = ppo_loss(new, torch.zeros(3), adv, ret, val, ent, torch.tensor([2.0, 1.0, 1.0]),
                        clip=0.2, value_coef=0.5, alpha=0.1)
    twice = torch.tensor([0, 0, 1, 2])
    doubled = ppo_loss(new[twice], torch.zeros(4), adv[twice], ret[twice], val[twice],
                       ent[twice], torch.ones(4, dtype=torch.bool),
                       clip=0.2, value_coef=0.5, alpha=0.1)
    for key in ("loss", "policy", "value", "entropy", "clip_frac", "approx_kl"):
        assert float(weighted[key]) == pytest.approx(float(doubled[key]), abs=1e-6), key


def test_near_obstacle_weight_changes_the_update():
    params = []
    for near_weight in (0.0, 3.0):
        torch.manual_seed(0)
        model = HRMRNavi(ModelConfig(hidden=16)).eval()
        rollout = _tiny_rollout(model)
        assert bool((sample_weights(rollout.obs, rollout.valid,
                                    MEPPOConfig(near_obstacle_weight=1.0)) > 1).any())
        cfg = MEPPOConfig(epochs=1, minibatches=1, near_obstacle_weight=near_weight)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
        update(model, opt, rollout, cfg, alpha=0.01, generator=torch.Generator().manual_seed(0))
        params.append(torch.cat([p.detach().flatten() for p in model.parameters()]))
    assert not torch.allclose(params[0], params[1])


@pytest.mark.parametrize("field, value", [("near_obstacle_weight", -1.0),
                                          ("near_obstacle_gap", 0.0)])
def test_near_obstacle_settings_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        MEPPOConfig(**{field: value})
