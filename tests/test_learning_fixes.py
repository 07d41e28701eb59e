"""Issue 10's causes, each pinned: the entropy MEPPO uses is the executed action's, the
timeout bootstrap sees the real final scene, per-robot progress credit, parked robots
removed, and the ORCA baseline's target-assignment rules and parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policies.model import squashed_entropy
from sim_node import BatchedNavEnv, ScenarioConfig
from sim_node.config import ConfigError
from sim_node.evaluate import evaluate
from sim_node.orca_baseline import OrcaController
from tests.test_sim_core import hand_env, place


def test_saturating_the_mean_lowers_the_entropy_used():
    log_std = torch.zeros(2)
    z = torch.zeros(2)
    centred = squashed_entropy(torch.zeros(2), log_std, z)
    saturated = squashed_entropy(torch.tensor([3.5, 0.0]), log_std, z)
    gauss = float(log_std.sum() + math.log(2 * math.pi * math.e))
    # the pre-squash Gaussian's entropy is the same in both; the executed action's is not
    assert float(saturated) < float(centred) - 5.0
    assert float(centred) == pytest.approx(gauss)  # tanh'(0) = 1
    # and its gradient pulls a saturated mean back towards the middle
    mean = torch.tensor([3.5, 0.0], requires_grad=True)
    squashed_entropy(mean, log_std, z).backward()
    assert float(mean.grad[0]) < -1.0


def test_policy_entropy_is_that_of_the_squashed_action():
    from policies.config import ModelConfig
    from policies.model import HRMRNavi, TorchObs, batched_forward
    from policies.synthetic import random_observation

    torch.manual_seed(0)
    model = HRMRNavi(ModelConfig()).eval()
    obs = TorchObs.from_numpy(random_observation(np.random.default_rng(0), 2, 3, 3))
    with torch.no_grad():
        base = batched_forward(model, obs, deterministic=True).entropy
        model.actor[-1].bias[0] += 4.0  # push the speed mean into tanh's flat part
        shifted = batched_forward(model, obs, deterministic=True).entropy
    assert bool((shifted < base - 2.0).all())


def test_speed_entropy_weight_frees_only_the_speed():
    """Weight 0: the entropy MEPPO maximises no longer pulls the speed mean away from v_pref,
    and the heading's pull is untouched."""
    from policies.config import MEPPOConfig, ModelConfig
    from policies.meppo import objective_entropy
    from policies.model import HRMRNavi, TorchObs, batched_forward
    from policies.synthetic import random_observation

    torch.manual_seed(0)
    model = HRMRNavi(ModelConfig())
    obs = TorchObs.from_numpy(random_observation(np.random.default_rng(0), 2, 3, 3))
    with torch.no_grad():
        model.actor[-1].bias[:2] += 1.5  # both means partly saturated
    grads = {}
    for weight in (1.0, 0.0):
        model.zero_grad()
        out = batched_forward(model, obs, deterministic=True)
        objective_entropy(out, weight).sum().backward()
        grads[weight] = model.actor[-1].bias.grad[:2].clone()
    assert float(grads[1.0][0]) < -0.1  # full weight: drag on the speed mean
    assert float(grads[0.0][0]) == pytest.approx(0.0, abs=1e-6)
    assert float(grads[0.0][1]) == pytest.approx(float(grads[1.0][1]))
    with pytest.raises(ValueError, match="speed_entropy_weight"):
        MEPPOConfig(speed_entropy_weight=1.5)


@pytest.mark.parametrize("alpha", [0.0, -0.01, float("nan"), float("inf")])
def test_an_entropy_temperature_whose_log_cannot_be_kept_is_refused_by_name(alpha):
    # it used to reach math.log in the trainer: "math domain error", naming nothing
    from policies.config import MEPPOConfig

    with pytest.raises(ValueError, match="alpha must be > 0 and finite"):
        MEPPOConfig(alpha=alpha)


def test_timeout_bootstrap_observation_sees_the_neighbours():
    env = hand_env(2, max_steps=2)
    place(env, [[0.0, 0.0], [0.5, 0.0]], targets=[[-1.0, -1.0], [1.0, 1.0]])
    for _ in range(2):
        res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[0, 1]]))
    assert res.truncated[0]
    final = res.final_obs
    # both robots were still in the scene when the step limit cut them off
    assert final.active[0].tolist() == [True, True]
    assert final.robots_mask[0, 0, 0] and final.robots_mask[0, 1, 0]
    assert final.comm_mask[0, 0, 1] and final.comm_mask[0, 1, 0]
    # the observation to act on next (no auto-reset: a frozen, finished env) has nobody
    assert not res.obs.active[0].any()


def test_own_progress_credits_the_robot_that_moved():
    rewards = {}
    for progress in ("team", "own"):
        env = hand_env(2, **{"reward": {"progress": progress, "distance_coef": 0.0,
                                         "discomfort_coef": 0.0}})
        place(env, [[0.0, 0.0], [1.0, 1.0]], theta=[0.0, 0.0],
              targets=[[1.0, 0.0], [-1.0, 1.0]])
        res = env.step(np.array([[0.2, 0.0]]), np.zeros((1, 2)), np.array([[0, 1]]))
        rewards[progress] = res.reward[0]
    step = 0.2 * 0.25
    assert rewards["own"].tolist() == pytest.approx([step, 0.0], abs=1e-6)
    assert rewards["team"].tolist() == pytest.approx([step / 2, step / 2], abs=1e-6)


def test_charged_target_switch_makes_progress_path_independent():
    """Drive 3 steps towards target 0, turn round, drive 3 steps towards target 1 (back to the
    start, halfway between them): `free` pays all six steps, `charged` nets the true zero."""
    paid = {}
    for switch in ("free", "charged"):
        env = hand_env(2, **{"reward": {"progress": "own", "distance_coef": 0.0,
                                         "discomfort_coef": 0.0, "target_switch": switch}})
        place(env, [[0.0, 0.0], [0.0, 1.2]], theta=[0.0, 0.0],
              targets=[[1.0, 0.0], [-1.0, 0.0]])
        total = 0.0
        for k in range(6):
            turn = np.pi if k == 3 else 0.0
            env.theta[0, 0] += turn  # a U-turn by hand (the command bounds turns to 60 deg)
            res = env.step(np.array([[0.2, 0.0]]), np.zeros((1, 2)),
                           np.array([[0 if k < 3 else 1, 0]]))
            total += float(res.reward[0, 0])
        paid[switch] = total
        np.testing.assert_allclose(env.pos[0, 0], [0.0, 0.0], atol=1e-9)
    step = 0.2 * 0.25
    assert paid["free"] == pytest.approx(6 * step, abs=1e-6)
    assert paid["charged"] == pytest.approx(0.0, abs=1e-6)


def test_parked_robots_removed_are_neither_seen_nor_hit():
    for mode, hit in (("obstacle", True), ("removed", False)):
        env = hand_env(2, parked_robots=mode)
        place(env, [[0.0, 0.0], [1.0, 0.0]], theta=[0.0, math.pi],
              targets=[[0.0, 0.0], [-1.0, 0.5]])
        res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[0, 1]]))
        assert res.arrived[0].tolist() == [True, False]
        assert bool(env.observe().robots_mask[0, 1].any()) == hit
        env.pos[0, 1] = [0.15, 0.0]  # robot 1 drives into the parked robot 0
        res = env.step(np.array([[0.0, 0.0]]), np.zeros((1, 2)), np.array([[0, 1]]))
        assert bool(res.collided[0, 1]) == hit


def test_bad_new_options_name_the_parameter():
    with pytest.raises(ConfigError, match="reward.progress"):
        ScenarioConfig.from_dict({"reward": {"progress": "mine"}})
    with pytest.raises(ConfigError, match="parked_robots"):
        ScenarioConfig.from_dict({"parked_robots": "gone"})
    with pytest.raises(ConfigError, match="robot_orca.time_horizon"):
        ScenarioConfig.from_dict({"robot_orca": {"time_horizon": 0}})
    with pytest.raises(ValueError, match="assignment"):
        OrcaController(assignment="telepathy")


def test_orca_assignment_rules():
    cfg = ScenarioConfig.from_dict({"num_robots": 2, "num_obstacles": 0})
    env = BatchedNavEnv(cfg, 1, seed=0, auto_reset=False)
    env.reset(0)
    # robot 0 is near both targets, robot 1 near neither: the optimal assignment sends robot 0
    # to the target that leaves robot 1 the shorter trip; nearest sends both to target 0
    env.pos[0] = [[0.0, 0.0], [1.0, 0.0]]
    env.targets[0] = [[0.1, 0.0], [-0.2, 0.0]]
    rules = {}
    for rule in ("optimal", "nearest", "paired"):
        orca = OrcaController(assignment=rule)
        orca.reset(env)
        rules[rule] = orca.assigned[0].tolist()
    assert rules == {"optimal": [1, 0], "nearest": [0, 0], "paired": [0, 1]}


def test_orca_parameters_come_from_the_scenario():
    base = {"num_robots": 3, "num_obstacles": 3}
    blind = {**base, "robot_orca": {"neighbor_dist": 0.05, "max_neighbors": 1,
                                    "time_horizon": 0.1, "time_horizon_obst": 0.1}}
    a = evaluate(OrcaController(), ScenarioConfig.from_dict(base), episodes=16, seed=3,
                 batch_size=16)
    b = evaluate(OrcaController(), ScenarioConfig.from_dict(blind), episodes=16, seed=3,
                 batch_size=16)
    assert a.metrics["collision_rate"] < b.metrics["collision_rate"]


@pytest.mark.parametrize("path,wider", [
    ("policies/checkpoints/hrmr-navi-r3.pt", {"intents": True}),
    ("policies/checkpoints/hrmr-navi-v6.pt", {"intents": True, "own_intent": True}),
], ids=["intents", "own_intent"])
def test_an_old_policy_widened_for_intents_acts_exactly_as_before(path, wider):
    from policies.checkpoint import load_checkpoint, widen_input_columns
    from policies.config import ModelConfig, model_config_of, to_dict
    from policies.model import HRMRNavi, TorchObs, batched_forward

    data = load_checkpoint(path)
    old_cfg = model_config_of(data["model_config"])
    old = HRMRNavi(old_cfg).eval()
    old.load_state_dict(data["model"])
    new = HRMRNavi(ModelConfig(**{**to_dict(old_cfg), **wider})).eval()
    new.load_state_dict(widen_input_columns(data["model"], new))
    env = BatchedNavEnv(ScenarioConfig.from_dict({"num_robots": 4}), 3, seed=2)
    env.reset()
    res = env.step(*env.random_actions(np.random.default_rng(0)))  # intents now announced
    obs = TorchObs.from_numpy(res.obs)
    assert bool(obs.targets[..., 4].any()) and bool(obs.targets[..., 6].any())
    with torch.no_grad():
        a = batched_forward(old, obs, deterministic=True)
        b = batched_forward(new, obs, deterministic=True)
    torch.testing.assert_close(a.raw, b.raw)
    torch.testing.assert_close(a.value, b.value)
    assert torch.equal(a.target, b.target)
    with pytest.raises(ValueError, match="intents"):
        ModelConfig(own_intent=True)
    with pytest.raises(ValueError, match="intents"):
        ModelConfig(architecture="ta", intents=True)


def test_slow_near_obstacle_share_counts_braking_near_obstacles():
    class Crawl:
        """Full speed, except below half v_pref with an obstacle within 0.3 m."""

        def reset(self, env):
            pass

        def act(self, env, obs):
            opos, _, _ = env.obstacle_state()
            d = np.linalg.norm(env.pos[:, :, None] - opos[:, None], axis=-1).min(axis=2)
            speed = np.where(d < 0.3, 0.0, env.config.v_pref)
            return speed, np.zeros_like(speed), np.tile(np.arange(env.num_robots),
                                                       (env.num_envs, 1))

    cfg = ScenarioConfig.from_dict({"num_robots": 3, "num_obstacles": 5})
    m = evaluate(Crawl(), cfg, episodes=8, seed=0).metrics
    assert m["near_obstacle_steps"] > 0 and m["slow_near_obstacle_share"] == 1.0
    full = evaluate(OrcaController(), cfg, episodes=8, seed=0).metrics
    assert full["slow_near_obstacle_share"] < 1.0


def test_speed_headroom_reaches_v_pref_at_a_finite_pre_squash_speed():
    from policies.config import ModelConfig
    from policies.model import to_env_action

    raw = torch.tensor([[-1.0, 0.3], [0.0, 0.0], [1.6, -0.2], [3.0, 0.0]])
    v_pref = torch.tensor(0.2)
    plain, turn = to_env_action(raw, v_pref, 1.0)
    torch.testing.assert_close(plain, (torch.tanh(raw[:, 0]) + 1) / 2 * 0.2)
    assert bool((plain < 0.2).all())  # the plain tanh never reaches v_pref
    wide, turn_wide = to_env_action(raw, v_pref, 1.0, speed_headroom=1.1)
    torch.testing.assert_close(turn_wide, turn)  # heading untouched
    torch.testing.assert_close(wide[:2], plain[:2] * 1.1)  # scaled below the cap ...
    assert wide[2].item() == wide[3].item() == pytest.approx(0.2)  # ... v_pref from u0 = 1.6
    with pytest.raises(ValueError, match="speed_headroom"):
        ModelConfig(speed_headroom=0.9)


def test_trainer_refuses_a_speed_entropy_bonus_above_the_speed_cap():
    """Above a headroom of 1 the speed entropy is that of the uncapped command, so its bonus
    would reward spread the robot never executes (scal run V trained so by mistake)."""
    from policies.config import MEPPOConfig, ModelConfig, RunConfig
    from policies.trainer import Trainer

    scenario = ScenarioConfig.from_dict({"num_robots": 1, "num_obstacles": 0})
    run = RunConfig(num_envs=1, steps_per_update=4)
    with pytest.raises(ValueError, match="speed_entropy_weight 0"):
        Trainer(scenario, ModelConfig(speed_headroom=1.1), MEPPOConfig(), run)
    Trainer(scenario, ModelConfig(speed_headroom=1.1), MEPPOConfig(speed_entropy_weight=0.0), run)
    Trainer(scenario, ModelConfig(), MEPPOConfig(), run)  # the plain squash keeps the bonus
