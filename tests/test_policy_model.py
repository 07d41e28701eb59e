"""HRMR-Navi model: shapes, masks, permutation equivariance, decentralised == batched."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policies.config import ModelConfig
from policies.model import (
    CLEARANCE_DIM,
    CLOSING_DIM,
    HRMRNavi,
    TorchObs,
    act,
    batched_forward,
    communication_hop,
    local_encoding,
)
from policies.synthetic import random_observation

torch.set_num_threads(1)


def _model(**kw) -> HRMRNavi:
    torch.manual_seed(0)
    return HRMRNavi(ModelConfig(**kw)).eval()


BASELINES = [{"architecture": "lstm", "hops": 0}, {"architecture": "ta"}]


@pytest.mark.parametrize("n", [1, 2, 3, 7, 20])
@pytest.mark.parametrize(
    "kw", [{}, {"hierarchical": False}, {"gcn_layers": 0}, {"hops": 0}, *BASELINES,
           {"obstacle_closing": True}, {"max_targets": 3}, {"clearance": True}]
)
def test_shapes_and_no_nan(n, kw):
    model = _model(hidden=32, **kw)
    obs = random_observation(np.random.default_rng(n), 3, n, 4)
    # empty groups: env 0 sees nothing at all, env 1 no obstacles
    obs.robots_mask[0] = False
    obs.obstacles_mask[0] = False
    obs.obstacles_mask[1] = False
    out = batched_forward(model, TorchObs.from_numpy(obs))
    assert out.raw.shape == (3, n, 2)
    assert out.target.shape == out.log_prob.shape == out.value.shape == (3, n)
    for x in (out.raw, out.log_prob, out.entropy, out.value):
        assert torch.isfinite(x).all()
    assert (out.target >= 0).all() and (out.target < n).all()


def test_no_obstacle_slots_and_gradients_finite():
    model = _model(hidden=16)
    obs = random_observation(np.random.default_rng(1), 2, 1, 0)
    out = batched_forward(model, TorchObs.from_numpy(obs))
    (out.log_prob.sum() + out.value.sum()).backward()
    for p in model.parameters():
        assert p.grad is None or torch.isfinite(p.grad).all()


def test_claimed_targets_are_never_chosen():
    model = _model(hidden=16)
    obs = random_observation(np.random.default_rng(2), 4, 5, 2)
    obs.targets[..., 3] = 1.0
    obs.targets[:, :, 2, 3] = 0.0  # only target 2 is free
    out = batched_forward(model, TorchObs.from_numpy(obs))
    assert (out.target == 2).all()


def test_permutation_equivariance():
    model = _model(hidden=32)
    obs = random_observation(np.random.default_rng(3), 2, 6, 3)
    perm = np.array([3, 0, 5, 1, 4, 2])
    pobs = random_observation(np.random.default_rng(3), 2, 6, 3)
    for name in (
        "ego",
        "robots",
        "robots_mask",
        "obstacles",
        "obstacles_mask",
        "targets",
        "targets_mask",
        "active",
        "robot_ids",
    ):
        setattr(pobs, name, getattr(obs, name)[:, perm])
    pobs.comm_mask = obs.comm_mask[:, perm][:, :, perm]
    a = batched_forward(model, TorchObs.from_numpy(obs), deterministic=True)
    b = batched_forward(model, TorchObs.from_numpy(pobs), deterministic=True)
    torch.testing.assert_close(a.raw[:, perm], b.raw, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.value[:, perm], b.value, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.log_prob[:, perm], b.log_prob, atol=1e-4, rtol=1e-5)
    assert torch.equal(a.target[:, perm], b.target)


def _decentralised(model, tobs, b, n, raw, target):
    """Every robot on its own: local encoding, K hops over received messages, act."""
    states = [local_encoding(model, tobs.robot(b, i)) for i in range(n)]
    for _ in range(model.config.hops):
        sent = [s.message() for s in states]
        new = []
        for i in range(n):
            nbs = [j for j in range(n) if tobs.comm_mask[b, i, j]]
            msgs = tuple(
                torch.stack([sent[j][c] for j in nbs])
                if nbs
                else torch.zeros(0, model.config.hidden)
                for c in range(3)
            )
            new.append(communication_hop(model, states[i], msgs))
        states = new
    return [act(model, states[i], action=(raw[b, i], target[b, i])) for i in range(n)]


@pytest.mark.parametrize(
    "kw", [{}, {"hops": 0}, {"hierarchical": False}, {"hops": 3}, *BASELINES,
           {"obstacle_closing": True}, {"max_targets": 3}, {"clearance": True}]
)
def test_decentralised_equals_batched(kw):
    model = _model(**kw)
    n = 6
    obs = random_observation(np.random.default_rng(4), 3, n, 3, comm_prob=0.0)
    # env 0: a chain 0-1-2-3-4 (neighbours beyond one hop), robot 5 alone;
    # env 1: nobody talks; env 2: everyone talks
    for i in range(4):
        obs.comm_mask[0, i, i + 1] = obs.comm_mask[0, i + 1, i] = True
    obs.comm_mask[2] = ~np.eye(n, dtype=bool)
    obs.robots_mask[1, 0] = False
    obs.obstacles_mask[1, 0] = False
    tobs = TorchObs.from_numpy(obs)
    with torch.no_grad():
        torch.manual_seed(1)
        batched = batched_forward(model, tobs)
        for b in range(3):
            singles = _decentralised(model, tobs, b, n, batched.raw, batched.target)
            for i, s in enumerate(singles):
                torch.testing.assert_close(s.value, batched.value[b, i], atol=1e-5, rtol=1e-5)
                # rtol 1e-4: a random model's log-probs reach ~840 (tanh's correction at a
                # large pre-squash action), where float32 rounding differs by CPU
                torch.testing.assert_close(s.log_prob, batched.log_prob[b, i], atol=1e-4, rtol=1e-4)
                torch.testing.assert_close(s.entropy, batched.entropy[b, i], atol=1e-5, rtol=1e-5)
            mean = batched_forward(model, tobs, deterministic=True)
            for i in range(n):
                single = act(model, _final_state(model, tobs, b, i, n), deterministic=True)
                torch.testing.assert_close(single.raw, mean.raw[b, i], atol=1e-5, rtol=1e-5)
                assert int(single.target) == int(mean.target[b, i])


def _final_state(model, tobs, b, i, n):
    states = [local_encoding(model, tobs.robot(b, j)) for j in range(n)]
    for _ in range(model.config.hops):
        sent = [s.message() for s in states]
        states = [
            communication_hop(
                model,
                states[j],
                tuple(
                    torch.stack([sent[m][c] for m in range(n) if tobs.comm_mask[b, j, m]])
                    if tobs.comm_mask[b, j].any()
                    else torch.zeros(0, model.config.hidden)
                    for c in range(3)
                ),
            )
            for j in range(n)
        ]
    return states[i]


def test_information_travels_beyond_one_hop():
    """With 2 hops, robot 0 of a chain 0-1-2 feels a change in robot 2's observation."""
    model = _model(hidden=32, hops=2)
    obs = random_observation(np.random.default_rng(5), 1, 3, 2, comm_prob=0.0)
    obs.comm_mask[0, 0, 1] = obs.comm_mask[0, 1, 0] = True
    obs.comm_mask[0, 1, 2] = obs.comm_mask[0, 2, 1] = True
    a = batched_forward(model, TorchObs.from_numpy(obs), deterministic=True)
    obs.ego[0, 2] += 1.0
    b = batched_forward(model, TorchObs.from_numpy(obs), deterministic=True)
    assert not torch.allclose(a.value[0, 0], b.value[0, 0])
    one_hop = _model(hidden=32, hops=1)
    c = batched_forward(one_hop, TorchObs.from_numpy(obs), deterministic=True)
    obs.ego[0, 2] -= 1.0
    d = batched_forward(one_hop, TorchObs.from_numpy(obs), deterministic=True)
    torch.testing.assert_close(c.value[0, 0], d.value[0, 0])


def test_lstm_reads_agents_farthest_first_and_ignores_padding():
    """Permuting the observed rows leaves the encoding unchanged (it sorts by distance), padding
    rows with garbage changes nothing, and a different distance order changes the encoding."""
    model = _model(hidden=16, architecture="lstm", hops=0)
    obs = random_observation(np.random.default_rng(7), 1, 4, 3)
    obs.robots_mask[:] = True
    obs.obstacles_mask[:] = True
    base = local_encoding(model, TorchObs.from_numpy(obs)).h_hat
    shuffled = random_observation(np.random.default_rng(7), 1, 4, 3)
    shuffled.robots_mask[:] = True
    shuffled.obstacles_mask[:] = True
    shuffled.obstacles = obs.obstacles[:, :, ::-1].copy()
    torch.testing.assert_close(local_encoding(model, TorchObs.from_numpy(shuffled)).h_hat, base)
    padded = random_observation(np.random.default_rng(7), 1, 4, 3)
    padded.robots_mask[:] = True
    padded.obstacles_mask[:] = True
    padded.obstacles_mask[:, :, 2] = False
    ref = local_encoding(model, TorchObs.from_numpy(padded)).h_hat
    padded.obstacles[:, :, 2] = 99.0  # a padded row's content must not matter
    torch.testing.assert_close(local_encoding(model, TorchObs.from_numpy(padded)).h_hat, ref)
    assert not torch.allclose(ref, base)
    reordered = random_observation(np.random.default_rng(7), 1, 4, 3)
    reordered.robots_mask[:] = True
    reordered.obstacles_mask[:] = True
    reordered.obstacles[..., 5] = -reordered.obstacles[..., 5]  # reverses the reading order
    assert not torch.allclose(local_encoding(model, TorchObs.from_numpy(reordered)).h_hat, base)


def test_baseline_configs_are_checked():
    with pytest.raises(ValueError, match="no communication"):
        ModelConfig(architecture="lstm", hops=2)
    with pytest.raises(ValueError, match="architecture"):
        ModelConfig(architecture="gnn")
    with pytest.raises(ValueError, match="hrmr architecture only"):
        ModelConfig(architecture="ta", gcn_layers=0)


@pytest.mark.parametrize("kw", [{}, {"hierarchical": False}, *BASELINES,
                                {"obstacle_closing": True}, {"max_targets": 3},
                                {"clearance": True}])
def test_a_robot_that_observes_nobody_still_acts(kw):
    """The robot node passes only the rows it observed: zero robots and zero obstacles."""
    model = _model(hidden=16, **kw)
    obs = random_observation(np.random.default_rng(8), 1, 2, 1)
    one = TorchObs.from_numpy(obs).robot(0, 0)
    one.robots, one.robots_mask = one.robots[:0], one.robots_mask[:0]
    one.obstacles, one.obstacles_mask = one.obstacles[:0], one.obstacles_mask[:0]
    state = local_encoding(model, one)
    for _ in range(model.config.hops):
        empty = torch.zeros(0, model.config.hidden)
        state = communication_hop(model, state, (empty, empty, empty))
    out = act(model, state, deterministic=True)
    assert out.raw.shape == (2,) and torch.isfinite(out.value)


def test_max_observed_bounds_the_rows_and_agrees_when_fewer_are_in_range():
    """k nearest robots and obstacles: identical to the full model while at most k are in
    range; with more in range the farther ones are not read."""
    from policies.model import model_columns
    from sim_node import BatchedNavEnv, ScenarioConfig

    full, bounded = _model(), _model(max_observed=4)
    bounded.load_state_dict(full.state_dict())
    few = BatchedNavEnv(ScenarioConfig.from_dict({"num_robots": 4, "num_obstacles": 4}), 3,
                        seed=1)
    obs = TorchObs.from_numpy(few.reset())
    with torch.no_grad():
        a = batched_forward(full, obs, deterministic=True)
        b = batched_forward(bounded, obs, deterministic=True)
    torch.testing.assert_close(a.raw, b.raw)
    crowd = BatchedNavEnv(ScenarioConfig.from_dict({"scenario": "scalability",
                                                    "num_robots": 20}), 2, seed=1)
    obs = TorchObs.from_numpy(crowd.reset())
    seen = model_columns(bounded, obs)
    assert seen.robots.shape[-2] == 4 and seen.obstacles.shape[-2] == 4
    assert bool((obs.robots_mask.sum(-1) > 4).any())  # more than k were in range
    torch.testing.assert_close(seen.robots, obs.robots[..., :4, :7])  # the nearest ones
    # 20 robots, so 19 robot slots: a robot with at most k robots and obstacles in range
    # decides exactly as with the full model (no communication, to compare robot by robot)
    full0, bounded0 = _model(hops=0), _model(hops=0, max_observed=4)
    bounded0.load_state_dict(full0.state_dict())
    with torch.no_grad():
        a = batched_forward(full0, obs, deterministic=True)
        b = batched_forward(bounded0, obs, deterministic=True)
    few_in_range = (obs.robots_mask.sum(-1) <= 4) & (obs.obstacles_mask.sum(-1) <= 4)
    assert bool(few_in_range.any()) and bool((~few_in_range).any())
    torch.testing.assert_close(a.raw[few_in_range], b.raw[few_in_range])
    assert not torch.allclose(a.raw[~few_in_range], b.raw[~few_in_range])
    with pytest.raises(ValueError, match="max_observed"):
        ModelConfig(max_observed=-1)


def _gather_targets(obs: TorchObs, rows: torch.Tensor) -> TorchObs:
    """obs with only the target rows `rows` (B, N, k), in that order."""
    cols = obs.targets.shape[-1]
    return TorchObs(**{**obs.__dict__,
                       "targets": obs.targets.gather(-2, rows[..., None].expand(*rows.shape, cols)),
                       "targets_mask": obs.targets_mask.gather(-1, rows)})


def test_max_targets_encodes_unclaimed_nearest_rows_and_reports_observation_rows():
    """k_t target rows: unobserved last, claimed after unclaimed, nearest first; the decision
    is the full model's on exactly those rows, its target given as the observation's row,
    and identical to the full model while there are at most k_t targets."""
    from policies.model import nearest_target_rows

    rng = np.random.default_rng(11)
    obs = random_observation(rng, 3, 12, 3)
    obs.targets[..., 3] = (rng.random(obs.targets.shape[:-1]) < 0.4).astype(np.float32)
    obs.targets_mask[0, 0, :5] = False
    tobs = TorchObs.from_numpy(obs)
    rows = nearest_target_rows(tobs.targets, tobs.targets_mask, 5, claimed_last=True)
    assert rows.shape == (3, 12, 5)
    for b, i in [(0, 0), (1, 3), (2, 11)]:
        t = obs.targets[b, i]
        key = [(not obs.targets_mask[b, i, j], t[j, 3] >= 0.5, t[j, 2], j) for j in range(12)]
        assert rows[b, i].tolist() == [k[-1] for k in sorted(key)[:5]]
    assert nearest_target_rows(tobs.targets, tobs.targets_mask, 12, True) is None
    assert nearest_target_rows(tobs.targets, tobs.targets_mask, 0, True) is None

    full, bounded = _model(hidden=32), _model(hidden=32, max_targets=5)
    bounded.load_state_dict(full.state_dict())
    with torch.no_grad():
        b = batched_forward(bounded, tobs, deterministic=True)
        a = batched_forward(full, _gather_targets(tobs, rows), deterministic=True)
        torch.testing.assert_close(b.raw, a.raw)
        torch.testing.assert_close(b.value, a.value)
        assert torch.equal(b.target, rows.gather(-1, a.target[..., None])[..., 0])
        # a sampled action scores to the log-probability it was sampled with
        gen = torch.Generator().manual_seed(3)
        sampled = batched_forward(bounded, tobs, generator=gen)
        scored = batched_forward(bounded, tobs, action=(sampled.raw, sampled.target))
        torch.testing.assert_close(scored.log_prob, sampled.log_prob)
        outside = torch.full_like(sampled.target, -1)
        with pytest.raises(ValueError, match="max_targets"):
            batched_forward(bounded, tobs, action=(sampled.raw, outside))
        few = TorchObs.from_numpy(random_observation(np.random.default_rng(12), 2, 5, 3))
        torch.testing.assert_close(batched_forward(full, few, deterministic=True).raw,
                                   batched_forward(bounded, few, deterministic=True).raw)
    with pytest.raises(ValueError, match="max_targets"):
        ModelConfig(max_targets=-2)


def test_obstacle_closing_features_describe_the_encounter():
    """Head-on, passing and receding obstacles: the closing speed, the time to the closest
    approach and the gap then are what constant velocities give; padded rows are zero."""
    from policies.model import CLOSING_HORIZON_S, obstacle_closing_features

    ego = torch.tensor([[0.2, 0.0, 0.05, 0.2, 0.0, 0.0]])  # robot at 0.2 m/s along x
    obstacles = torch.tensor([[
        [1.0, 0.0, -0.2, 0.0, 0.05, 1.0],   # head-on: closing at 0.4 m/s, meets in 2.5 s
        [1.0, 0.5, -0.2, 0.0, 0.05, 5 ** 0.5 / 2],  # passes 0.5 m to the left after 2.5 s
        [-1.0, 0.0, -0.2, 0.0, 0.05, 1.0],  # behind and moving away (relative)
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],     # padding
    ]])
    mask = torch.tensor([[True, True, True, False]])
    f = obstacle_closing_features(ego, obstacles, mask)[0]
    # in the robot's units (v_pref 0.2 m/s): speeds / v_pref, times in s, gaps / v_pref
    torch.testing.assert_close(f[0], torch.tensor([-2.0, 0.0, 2.0, 2.5, -0.5, 4.5]))
    torch.testing.assert_close(f[1, 3:5], torch.tensor([2.5, 2.0]))
    assert f[2, 2] < 0 and f[2, 3] == 0 and torch.isclose(f[2, 4], torch.tensor(4.5))
    far = obstacles.clone()
    far[0, 0, 0] = far[0, 0, 5] = 10.0  # meets in 25 s: clipped to the horizon
    assert obstacle_closing_features(ego, far, mask)[0, 0, 3] == CLOSING_HORIZON_S
    assert torch.equal(f[3], torch.zeros(6))


def test_clearance_features_time_each_command_of_the_fan():
    """Head-on obstacle, a robot parked to the left, a receding obstacle, padding: the time
    until each command touches something is what straight lines give: 1 - t / horizon."""
    from policies.model import CLEARANCE_HORIZON_S, CLEARANCE_TURNS, clearance_features

    ego = torch.tensor([[0.2, 0.0, 0.05, 0.2, 0.0, 0.0]])  # at v_pref 0.2 m/s along x
    obstacles = torch.tensor([[
        [1.0, 0.0, -0.2, 0.0, 0.05, 1.0],   # head-on at 0.2 m/s
        [-1.0, 0.0, -0.2, 0.0, 0.05, 1.0],  # behind, moving away from a robot that stops
        [0.1, 0.0, 0.0, 0.0, 0.05, 0.1],    # padding (it would touch at once)
    ]])
    robots = torch.zeros(1, 2, 11)
    robots[0, 0, :7] = torch.tensor([0.5, 0.3, 0.0, 0.0, 0.05, 0.583, 1.0])  # parked ahead-left
    obs = TorchObs(ego, robots, torch.tensor([[True, False]]), obstacles,
                   torch.tensor([[True, True, False]]), torch.zeros(1, 1, 4),
                   torch.ones(1, 1, dtype=torch.bool), torch.ones(1, dtype=torch.bool))
    f = 1.0 - clearance_features(obs)[0]  # t / horizon
    k = CLEARANCE_TURNS
    obstacle, robot = f[: k + 1], f[k + 1:]
    horizon = CLEARANCE_HORIZON_S
    # straight ahead: closing at 0.4 m/s over a 0.9 m gap; stopped: 0.2 m/s, 4.5 s > horizon
    assert obstacle[k // 2].item() == pytest.approx(2.25 / horizon, abs=1e-5)
    assert obstacle[k].item() == 1.0
    # a turn of 60 degrees either way closes more slowly than straight ahead, symmetrically
    assert obstacle[0].item() == pytest.approx(obstacle[k - 1].item(), abs=1e-6)
    assert obstacle[0] > obstacle[k // 2]
    # the robot parked at (0.5, 0.3), 31 degrees to the left: only the 30-degree turn meets
    # it, after the distance along it less the chord within the 0.1 m reach; stopping never
    along = 0.5 * math.cos(math.pi / 6) + 0.3 * math.sin(math.pi / 6)
    off = 0.34 - along ** 2
    assert robot[6].item() == pytest.approx((along - math.sqrt(0.01 - off)) / 0.2 / horizon,
                                            abs=1e-4)
    assert torch.equal(torch.cat([robot[:6], robot[7:]]), torch.ones(k))
    # touching now is 1 whatever the command; with nothing observed every command is clear (0)
    touching = obs.map(lambda x: x.clone())
    touching.obstacles_mask[0, 2] = True
    assert torch.equal(clearance_features(touching)[0, : k + 1], torch.ones(k + 1))
    alone = TorchObs(ego[0], robots[0, :0], torch.zeros(0, dtype=torch.bool), obstacles[0, :0],
                     torch.zeros(0, dtype=torch.bool), torch.zeros(1, 4),
                     torch.ones(1, dtype=torch.bool), torch.tensor(True))
    assert torch.equal(clearance_features(alone), torch.zeros(2 * (k + 1)))


@pytest.mark.parametrize("option, widened", [
    ("obstacle_closing", {"f_o": CLOSING_DIM}),
    ("clearance", {"actor": CLEARANCE_DIM, "critic": CLEARANCE_DIM}),
    ("last_turn", {"f_ego": 1}),
])
def test_new_input_columns_widened_from_an_older_policy_start_as_that_policy(option, widened):
    """--init-from with --obstacle-closing, --clearance or --last-turn: the zero-padded first layers
    compute what the old ones did, and the new columns change the decision once their
    weights are not zero."""
    from policies.checkpoint import widen_input_columns

    old, new = _model(hidden=32), _model(hidden=32, **{option: True})
    new.load_state_dict(widen_input_columns(old.state_dict(), new))
    obs = TorchObs.from_numpy(random_observation(np.random.default_rng(5), 2, 6, 4))
    with torch.no_grad():
        a = batched_forward(old, obs, deterministic=True)
        b = batched_forward(new, obs, deterministic=True)
        torch.testing.assert_close(a.raw, b.raw)
        torch.testing.assert_close(a.value, b.value)
        for layer, columns in widened.items():
            getattr(new, layer)[0].weight[:, -columns:] = 0.5
        c = batched_forward(new, obs, deterministic=True)
    assert not torch.allclose(a.raw, c.raw)
    if "critic" in widened:
        assert not torch.allclose(a.value, c.value)
    if option == "obstacle_closing":
        with pytest.raises(ValueError, match="obstacle_closing"):
            ModelConfig(architecture="ta", obstacle_closing=True)


def test_a_fine_tune_at_another_clearance_gain_starts_as_the_source_policy():
    """--init-from a clearance checkpoint with another --clearance-gain: the heads read the
    columns times the gain, so the rescaled weights decide as the source did, while the same
    weights read at the new gain (no rescale) decide differently; a bad gain is refused."""
    from policies.checkpoint import regain_clearance_columns, source_clearance_gain
    from policies.config import to_dict

    source = _model(hidden=32, clearance=True)
    with torch.no_grad():
        for head in (source.actor, source.critic):
            head[0].weight[:, -CLEARANCE_DIM:] = 0.3
    checkpoint = {"model_config": to_dict(source.config), "model": source.state_dict()}
    assert source_clearance_gain(checkpoint) == 1.0
    assert source_clearance_gain({"model_config": to_dict(ModelConfig()), "model": {}}) is None
    tuned = _model(hidden=32, clearance=True, clearance_gain=10.0)
    obs = TorchObs.from_numpy(random_observation(np.random.default_rng(5), 2, 6, 4))
    with torch.no_grad():
        a = batched_forward(source, obs, deterministic=True)
        tuned.load_state_dict(source.state_dict())
        unscaled = batched_forward(tuned, obs, deterministic=True)
        tuned.load_state_dict(regain_clearance_columns(source.state_dict(), 1.0, 10.0))
        b = batched_forward(tuned, obs, deterministic=True)
    torch.testing.assert_close(a.raw, b.raw)
    torch.testing.assert_close(a.value, b.value)
    assert not torch.allclose(a.raw, unscaled.raw)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="clearance_gain"):
            ModelConfig(clearance=True, clearance_gain=bad)
    with pytest.raises(ValueError, match="needs clearance"):
        ModelConfig(clearance_gain=10.0)


def test_a_new_default_never_changes_an_old_checkpoint():
    """Checkpoints saved before `max_observed` and `intents` existed load with what they were
    trained with (everything in range, no intent columns), not with today's defaults."""
    from policies.config import model_config_of, to_dict

    old = {k: v for k, v in to_dict(ModelConfig()).items()
           if k not in ("max_observed", "max_targets", "intents")}
    assert ModelConfig().max_observed == 8 and ModelConfig().max_targets == 0
    assert (model_config_of(old).max_observed, model_config_of(old).intents) == (0, False)
    assert model_config_of(old).max_targets == 0
    assert model_config_of(to_dict(ModelConfig(max_observed=5))).max_observed == 5
    with pytest.raises(ValueError, match="unknown"):
        model_config_of({**old, "hiden": 3})


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_relational_gcn_is_eq_6_to_8_on_every_row(layers):
    """The GCN multiplies only row 0 in its last layer; the output must be row 0 of Eq. 8
    iterated on all rows, H <- relu(R H W^l + H), with padded rows masked as keys."""
    from policies.model import RelationalGCN, masked_softmax

    torch.manual_seed(layers)
    gcn = RelationalGCN(16, layers)
    a = torch.randn(5, 7, 9, 16)
    mask = torch.rand(5, 7, 9) < 0.6
    mask[..., 0] = True

    def eq_8(a):
        logits = gcn.w_theta(a) @ gcn.w_phi(a).transpose(-1, -2) * gcn.scale
        relation = masked_softmax(logits, mask.unsqueeze(-2))
        h = a
        for layer in gcn.layers:
            h = torch.relu(relation @ layer(h) + h)
        return h[..., 0, :]

    with torch.no_grad():
        torch.testing.assert_close(gcn(a, mask), eq_8(a), atol=1e-5, rtol=1e-5)
        gcn.w_phi.weight.mul_(-2.0)  # an in-place change (an optimiser step) voids the cache
        torch.testing.assert_close(gcn(a, mask), eq_8(a), atol=1e-5, rtol=1e-5)
        gcn.load_state_dict({k: torch.randn_like(v) for k, v in gcn.state_dict().items()})
        torch.testing.assert_close(gcn(a, mask), eq_8(a), atol=1e-4, rtol=1e-4)
    # with a gradient, W_theta and W_phi get theirs as from the two products (float64: the
    # random weights above make logits large enough for float32 rounding to show)
    gcn, a = gcn.double(), a.double()
    grads = []
    for forward in (gcn, lambda a, mask: eq_8(a)):
        gcn.zero_grad()
        forward(a, mask).square().sum().backward()
        grads.append(torch.cat([p.grad.flatten() for p in gcn.parameters()]))
    torch.testing.assert_close(grads[0], grads[1], atol=1e-8, rtol=1e-8)


def test_group_attention_is_the_weighting_of_eq_10():
    from policies.model import group_attention

    torch.manual_seed(0)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()
    obs = TorchObs.from_numpy(random_observation(np.random.default_rng(4), 3, 4, 3))
    with torch.no_grad():
        gamma = group_attention(model, obs)
    assert gamma.shape == (3, 4, 2)
    torch.testing.assert_close(gamma.sum(-1), torch.ones(3, 4))
    only_robots = obs.robots_mask.any(-1) & ~obs.obstacles_mask.any(-1)
    assert (gamma[..., 1][only_robots] == 0).all()  # no obstacle observed: no weight on them
    with pytest.raises(ValueError, match="hierarchical"):
        group_attention(HRMRNavi(ModelConfig(hidden=16, hierarchical=False)), obs)


def _scored(model, obs, action, packed):
    """Log-prob, value and entropy of stored actions, and the gradient of their sum."""
    model.zero_grad()
    out = batched_forward(model, obs, action=action, packed=packed)
    (out.log_prob.sum() + out.value.sum() + out.entropy.sum()).backward()
    return out, [p.grad.clone() for p in model.parameters()]


@pytest.mark.parametrize("kw", [{}, {"intents": True, "obstacle_closing": True},
                                {"max_observed": 0}, {"gcn_layers": 3}])
def test_packed_groups_score_and_differentiate_as_the_padded_batch(kw):
    """The update's packed encoding (each robot-step's group GCNs on its observed rows only)
    gives the padded batch's log-probs, values, entropies and gradients, for robots that
    observe nobody, some, and more than k."""
    from sim_node import BatchedNavEnv, ScenarioConfig

    model = _model(**kw)
    env = BatchedNavEnv(ScenarioConfig.from_dict({"scenario": "scalability", "num_robots": 20}),
                        6, seed=2)
    obs = TorchObs.from_numpy(env.reset())
    counts = obs.robots_mask.sum(-1)
    assert bool((counts == 0).any()) and bool((counts > 8).any())
    with torch.no_grad():
        sampled = batched_forward(model, obs, generator=torch.Generator().manual_seed(0))
    action = (sampled.raw, sampled.target)
    padded, padded_grads = _scored(model, obs, action, packed=False)
    packed, packed_grads = _scored(model, obs, action, packed=True)
    for name in ("log_prob", "value", "entropy"):
        torch.testing.assert_close(getattr(packed, name), getattr(padded, name),
                                   rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(packed.log_prob, sampled.log_prob, rtol=1e-5, atol=1e-5)
    for a, b in zip(packed_grads, padded_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_packed_groups_fall_back_when_observed_rows_are_not_first():
    """Packing drops the rows after each robot's count; with a gap in a mask (an observation
    the simulator never builds) that would drop an observed row, so the padded path runs."""
    from policies.model import _rows_are_prefixes

    model = _model(hidden=32)
    obs = TorchObs.from_numpy(random_observation(np.random.default_rng(3), 2, 6, 4))
    obs.robots_mask[0, 0] = torch.tensor([False, True, True, False, False])
    assert not _rows_are_prefixes(obs)
    with torch.no_grad():
        a = batched_forward(model, obs, deterministic=True)
        b = batched_forward(model, obs, deterministic=True, packed=True)
    torch.testing.assert_close(a.raw, b.raw, rtol=0, atol=0)


def test_thin_input_linear_is_nn_linear():
    """ThinInputLinear only changes how autograd multiplies: the same outputs, gradients,
    initialisation and state-dict keys as nn.Linear, for any leading dims."""
    from policies.model import ThinInputLinear

    torch.manual_seed(3)
    thin = ThinInputLinear(5, 16)
    torch.manual_seed(3)
    plain = torch.nn.Linear(5, 16)
    assert list(thin.state_dict()) == list(plain.state_dict())
    assert torch.equal(thin.weight, plain.weight) and torch.equal(thin.bias, plain.bias)
    for shape in [(5,), (7, 5), (3, 4, 6, 5)]:
        x = torch.randn(*shape)
        g = torch.randn(*shape[:-1], 16)
        outs = []
        for layer in (thin, plain):
            layer.zero_grad()
            y = layer(x)
            y.backward(g)
            outs.append((y.detach(), layer.weight.grad.clone(), layer.bias.grad.clone()))
        for a, b in zip(*outs, strict=True):
            assert a.shape == b.shape
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    model = HRMRNavi(ModelConfig())
    assert isinstance(model.target_row[0], ThinInputLinear)
    assert not isinstance(model.target_row[2], ThinInputLinear)  # 128 inputs: plain


def test_target_scores_gradient():
    """The target logits' hand-written backward against finite differences (float64)."""
    from policies.model import _TargetScores

    emb = torch.randn(3, 2, 6, 5, dtype=torch.float64, requires_grad=True)
    query = torch.randn(3, 2, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_TargetScores.apply, (emb, query))
    torch.testing.assert_close(_TargetScores.apply(emb, query),
                               (emb @ query.unsqueeze(-1)).squeeze(-1))


def test_target_pooling_with_and_without_masked_rows():
    """All targets known (the simulator's case) pools by a plain mean; with a row masked the
    masked mean must equal the mean over the known rows alone."""
    model = HRMRNavi(ModelConfig())
    obs = TorchObs.from_numpy(random_observation(np.random.default_rng(1), 4, 3, 2, 5))
    full = local_encoding(model, obs)
    cut = TorchObs(obs.ego, obs.robots, obs.robots_mask, obs.obstacles, obs.obstacles_mask,
                   obs.targets[..., :4, :], obs.targets_mask[..., :4], obs.active, obs.comm_mask)
    masked = obs.targets_mask.clone()
    masked[..., 4] = False
    hidden = TorchObs(obs.ego, obs.robots, obs.robots_mask, obs.obstacles, obs.obstacles_mask,
                      obs.targets, masked, obs.active, obs.comm_mask)
    torch.testing.assert_close(local_encoding(model, hidden).target_enc,
                               local_encoding(model, cut).target_enc, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(full.target_enc, local_encoding(model, cut).target_enc)


def test_relu_mean_gradient():
    """The fused last ReLU + mean over the target rows against finite differences (float64),
    with either output's gradient alone and both together."""
    from policies.model import _ReluMean

    z = torch.randn(3, 2, 6, 5, dtype=torch.float64, requires_grad=True)
    emb, pooled = _ReluMean.apply(z)
    torch.testing.assert_close(emb, torch.relu(z))
    torch.testing.assert_close(pooled, torch.relu(z).mean(-2))
    w_emb = torch.randn(3, 2, 6, 5, dtype=torch.float64)
    w_pool = torch.randn(3, 2, 5, dtype=torch.float64)
    for use in [(1.0, 1.0), (1.0, 0.0), (0.0, 1.0)]:
        assert torch.autograd.gradcheck(
            lambda z, use=use: use[0] * (_ReluMean.apply(z)[0] * w_emb).sum()
            + use[1] * (_ReluMean.apply(z)[1] * w_pool).sum(), (z,))
    assert torch.autograd.gradcheck(lambda z: _ReluMean.apply(z)[1], (z,))
