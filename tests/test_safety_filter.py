"""The reactive safety filter (policies.safety_filter) and the trainer's safety teacher built on
it: what it replaces, what it leaves alone, and that the teacher's term pulls the policy's mean
towards its labels."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from policies.config import MEPPOConfig, ModelConfig
from policies.meppo import update
from policies.model import HRMRNavi, from_env_action, to_env_action
from policies.safety_filter import (
    Kinematics,
    constant_velocity_paths,
    filter_env_commands,
    safer_commands,
)
from policies.trainer import collect_rollout
from sim_node.config import ScenarioConfig
from sim_node.env import BatchedNavEnv
from tests.test_policy_meppo import _tiny_rollout

torch.set_num_threads(1)

KIN = Kinematics(robot_radius=0.05, v_pref=0.2, max_turn=math.pi / 3, dt=0.25,
                 detection_range=1.0)


def _filter(robot_xy, theta, obstacle_xy, obstacle_vel, speed=0.2, turn=0.0, horizon=8):
    """One env, one robot per entry of robot_xy, obstacles as given (radius 0.05)."""
    pos = np.asarray(robot_xy, float)[None]
    opos = np.asarray(obstacle_xy, float)[None]
    ovel = np.asarray(obstacle_vel, float)[None]
    n = pos.shape[1]
    paths = constant_velocity_paths(opos, ovel, KIN.dt, horizon)
    return safer_commands(pos, np.full((1, n), theta), np.ones((1, n), bool),
                          np.full((1, n), speed), np.full((1, n), turn), opos, paths,
                          np.full((1, opos.shape[1]), 0.05), KIN)


def test_a_robot_driving_into_an_oncoming_obstacle_gets_a_command_that_stays_clear():
    # robot at the origin heading +x at v_pref, obstacle 0.5 m ahead coming at 0.2 m/s: they
    # meet in about 1.25 s (5 steps) on the straight line
    speed, turn, replaced = _filter([[0.0, 0.0]], 0.0, [[0.5, 0.0]], [[-0.2, 0.0]])
    assert replaced.tolist() == [[True]]
    heading = turn[0, 0]
    vel = np.array([[np.cos(heading), np.sin(heading)]]) * speed[0, 0]
    opos = np.array([[0.5, 0.0]])
    for k in range(1, 9):  # the replacement's straight line stays clear over the horizon
        gap = np.linalg.norm(vel[0] * k * KIN.dt - (opos[0] + np.array([-0.2, 0.0]) * k * KIN.dt))
        assert gap >= 0.1


def test_a_margin_never_gives_up_a_command_that_avoids_contact_longer():
    """A crowded batch: 300 robots heading at random among 40 oncoming obstacles.  Wherever
    the plain filter saves a robot, the filter with a margin replaces its command too, and
    the command it picks stays out of contact at least as long: in a tight spot where every
    candidate enters the margin at once, the margin is only a tie-break."""
    from policies.safety_filter import _velocities, first_touch

    rng = np.random.default_rng(3)
    pos = rng.uniform(-1.0, 1.0, size=(1, 300, 2))
    theta = rng.uniform(-np.pi, np.pi, size=(1, 300))
    opos = rng.uniform(-1.0, 1.0, size=(1, 40, 2))
    ovel = -0.2 * opos / np.linalg.norm(opos, axis=-1, keepdims=True)
    paths = constant_velocity_paths(opos, ovel, KIN.dt, 8)
    orad = np.full((1, 40), 0.05)
    args = (pos, theta, np.ones((1, 300), bool), np.full((1, 300), 0.2), np.zeros((1, 300)),
            opos, paths, orad, KIN)

    def contact(speed, turn):
        vel = _velocities(theta, speed, turn)[..., None, :]
        seen = np.linalg.norm(pos[:, :, None] - opos[:, None], axis=-1) < KIN.detection_range
        return first_touch(pos, vel, paths, orad, seen, KIN.robot_radius, KIN.dt, 0.0)[..., 0]

    plain_speed, plain_turn, plain_replaced = safer_commands(*args)
    wide_speed, wide_turn, wide_replaced = safer_commands(*args, margin=0.08)
    assert plain_replaced.sum() >= 20  # the batch has tight spots
    assert not (plain_replaced & ~wide_replaced).any()
    assert wide_replaced.sum() > plain_replaced.sum()
    assert (contact(wide_speed, wide_turn) >= contact(plain_speed, plain_turn)).all()


def test_commands_with_nothing_in_the_way_are_kept():
    # obstacle behind and moving away; obstacle ahead but beyond the detection range
    for obstacle, vel in (([-0.5, 0.0], [-0.2, 0.0]), ([1.2, 0.0], [-0.3, 0.0])):
        speed, turn, replaced = _filter([[0.0, 0.0]], 0.0, [obstacle], [vel], speed=0.15,
                                        turn=0.2)
        assert not replaced.any()
        assert speed[0, 0] == pytest.approx(0.15) and turn[0, 0] == pytest.approx(0.2)


def test_a_robot_that_cannot_do_better_keeps_its_command():
    # boxed in by four obstacles closing from every side: every grid command touches one at
    # the first step, so nothing stays clear longer than the policy's own command
    ring = [[0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]]
    vel = [[-0.2, 0.0], [0.2, 0.0], [0.0, -0.2], [0.0, 0.2]]
    speed, turn, replaced = _filter([[0.0, 0.0]], 0.0, ring, vel, speed=0.1, turn=0.3)
    assert not replaced.any()
    assert speed[0, 0] == pytest.approx(0.1) and turn[0, 0] == pytest.approx(0.3)


def test_the_filter_reads_a_batched_env_and_only_replaces_active_robots():
    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=12, num_obstacles=10)
    env = BatchedNavEnv(cfg, 4, seed=3, auto_reset=False)
    env.reset(3)
    env.active[0] = False
    # everybody drives straight at full speed: some robot sees an obstacle ahead
    full = np.full((4, 12), cfg.v_pref)
    hits = 0
    for _ in range(60):
        speed, turn, replaced = filter_env_commands(env, full, np.zeros((4, 12)), horizon=8)
        assert not replaced[0].any()
        hits += int(replaced.sum())
        assert np.all((speed >= 0) & (speed <= cfg.v_pref))
        assert np.all(np.abs(turn) <= cfg.max_turn + 1e-12)
        env.step(full, np.zeros((4, 12)), np.zeros((4, 12), np.int64))
    assert hits > 0


@pytest.mark.parametrize("headroom", [1.0, 1.3])
def test_from_env_action_inverts_to_env_action(headroom):
    raw = torch.tensor([[-1.2, 0.4], [0.3, -1.5], [0.0, 0.0]])
    v_pref = torch.full((3,), 0.2)
    speed, turn = to_env_action(raw, v_pref, math.pi / 3, headroom)
    back = from_env_action(speed, turn, v_pref, math.pi / 3, headroom)
    speed2, turn2 = to_env_action(back, v_pref, math.pi / 3, headroom)
    torch.testing.assert_close(speed2, speed)
    torch.testing.assert_close(turn2, turn)
    # v_pref maps to a raw that gives v_pref (the smallest, with headroom)
    top = from_env_action(torch.tensor([0.2]), torch.tensor([0.0]), v_pref[:1], math.pi / 3,
                          headroom)
    assert to_env_action(top, v_pref[:1], math.pi / 3, headroom)[0].item() == pytest.approx(
        0.2, abs=0.002)


def _taught_rollout(label: float):
    """A tiny model and rollout whose first robot the teacher labels `label` (pre-squash) at
    every step."""
    torch.manual_seed(0)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()
    rollout = _tiny_rollout(model)
    shape = rollout.valid.shape
    rollout.teacher_raw = torch.full((*shape, 2), label)
    rollout.teacher_mask = torch.zeros(shape, dtype=torch.bool)
    rollout.teacher_mask[:, :, 0] = True
    return model, rollout


def test_the_teacher_term_pulls_the_mean_towards_its_labels():
    model, rollout = _taught_rollout(1.5)
    shape = rollout.valid.shape

    def distance() -> float:
        from policies.model import batched_forward
        flat = rollout.obs.map(lambda x: x.reshape(-1, *x.shape[2:]))
        with torch.no_grad():
            mean = batched_forward(model, flat).mean.reshape(*shape, 2)
        return float(((mean - 1.5) ** 2)[rollout.teacher_mask].mean())

    before = distance()
    cfg = MEPPOConfig(epochs=4, minibatches=1, teacher_weight=20.0, learning_rate=3e-3)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    stats = {}
    for _ in range(5):
        stats = update(model, opt, rollout, cfg, alpha=0.01,
                       generator=torch.Generator().manual_seed(0))
    assert distance() < 0.5 * before
    assert stats["taught"] == pytest.approx(1 / 3)
    assert stats["teacher"] > 0.0


def test_in_command_space_a_label_on_the_squashs_edge_costs_what_the_command_differs():
    """A mean at 96% of v_pref labelled full speed (the grid's nearest speed, u = 2.65):
    pre-squash that costs far more than a heading change of a fifth of max_turn, as a
    command far less."""
    from policies.meppo import teacher_loss
    v_pref = torch.tensor([0.2])
    mean = torch.tensor([[1.6, 0.0]])
    full_speed = from_env_action(torch.tensor([0.2]), torch.tensor([0.0]), v_pref, math.pi / 3)
    mean_speed = to_env_action(mean, v_pref, math.pi / 3)[0]
    turned = from_env_action(mean_speed, torch.tensor([0.2 * math.pi / 3]), v_pref, math.pi / 3)
    taught, valid = torch.ones(1, dtype=torch.bool), torch.ones(1)

    def loss(label, space):
        return float(teacher_loss(mean, label, taught, valid, space))

    assert loss(full_speed, "raw") > 10 * loss(turned, "raw")
    assert loss(full_speed, "command") < 0.2 * loss(turned, "command")
    expected = ((torch.tanh(mean) - torch.tanh(turned)) ** 2).sum()
    assert loss(turned, "command") == pytest.approx(float(expected))


def _zero_step_teacher(loss_args, **config):
    """The teacher term of `_taught_rollout`'s model as it is, for each of `loss_args` (the
    space and part arguments of `teacher_loss`), and the term one update with a zero step
    size and `config` reports: which setting the config's value reached."""
    from policies.meppo import teacher_loss
    from policies.model import batched_forward
    model, rollout = _taught_rollout(2.5)
    shape = rollout.valid.shape
    flat = rollout.obs.map(lambda x: x.reshape(-1, *x.shape[2:]))
    with torch.no_grad():
        mean = batched_forward(model, flat).mean.reshape(*shape, 2)
    expected = {args: float(teacher_loss(mean, rollout.teacher_raw, rollout.teacher_mask,
                                         rollout.valid, *args)) for args in loss_args}
    cfg = MEPPOConfig(epochs=1, minibatches=1, teacher_weight=1.0, learning_rate=0.0, **config)
    opt = torch.optim.Adam(model.parameters(), lr=0.0)
    stats = update(model, opt, rollout, cfg, alpha=0.01, generator=torch.Generator().manual_seed(0))
    return expected, stats["teacher"]


@pytest.mark.parametrize("space", ["raw", "command"])
def test_the_update_takes_the_teacher_term_in_the_configs_space(space):
    expected, got = _zero_step_teacher([("raw",), ("command",)], teacher_space=space)
    assert expected[("raw",)] > 2 * expected[("command",)]
    assert got == pytest.approx(expected[(space,)], rel=1e-4)


def test_the_teacher_term_pulls_only_the_parts_of_the_command_it_is_given():
    """A label off in both parts: each part's term is that part's squared distance, the two
    add up to the whole, and a part's term gives the other part no gradient."""
    from policies.meppo import teacher_loss
    mean = torch.tensor([[0.5, -0.2], [1.0, 0.3]], requires_grad=True)
    label = torch.tensor([[1.5, 0.4], [0.0, 0.3]])
    taught, valid = torch.tensor([True, True]), torch.ones(2)
    parts = {c: teacher_loss(mean, label, taught, valid, "raw", c)
             for c in ("both", "speed", "heading")}
    value = {c: float(p.detach()) for c, p in parts.items()}
    assert value["speed"] == pytest.approx((1.0 + 1.0) / 2)
    assert value["heading"] == pytest.approx((0.36 + 0.0) / 2)
    assert value["both"] == pytest.approx(value["speed"] + value["heading"])
    (grad,) = torch.autograd.grad(parts["speed"], mean)
    assert torch.all(grad[:, 1] == 0.0) and torch.all(grad[:, 0] != 0.0)
    (grad,) = torch.autograd.grad(parts["heading"], mean)
    assert torch.all(grad[:, 0] == 0.0) and grad[0, 1] != 0.0


@pytest.mark.parametrize("components", ["speed", "heading"])
def test_the_update_takes_the_teacher_term_on_the_configs_parts(components):
    expected, got = _zero_step_teacher([("raw", "speed"), ("raw", "heading")],
                                       teacher_components=components)
    assert min(expected.values()) > 0.0
    assert got == pytest.approx(expected[("raw", components)], rel=1e-4)
    with pytest.raises(ValueError, match="teacher_components must be one of"):
        MEPPOConfig(teacher_weight=1.0, teacher_components="turn")
    with pytest.raises(ValueError, match="teacher_components needs teacher_weight"):
        MEPPOConfig(teacher_components=components)


def test_collect_rollout_labels_a_subset_of_the_valid_steps():
    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=12, num_obstacles=20)
    env = BatchedNavEnv(cfg, 2, seed=5)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()
    rollout, _, _ = collect_rollout(env, model, env.reset(seed=5), 40, cfg.max_turn,
                                    torch.Generator().manual_seed(0), teacher_horizon=8)
    assert rollout.teacher_raw.shape == (*rollout.valid.shape, 2)
    assert not (rollout.teacher_mask & ~rollout.valid.bool()).any()
    assert rollout.teacher_mask.any()
    assert torch.isfinite(rollout.teacher_raw).all()
    # the same states (the teacher never changes what is executed) with every robot avoided
    # too: the robots reach the labels (76 labelled robot-steps without them, 103 with them)
    with_robots, _, _ = collect_rollout(env, model, env.reset(seed=5), 40, cfg.max_turn,
                                        torch.Generator().manual_seed(0), teacher_horizon=8,
                                        teacher_robots="all")
    assert torch.equal(with_robots.raw, rollout.raw)
    assert with_robots.teacher_mask.sum() > rollout.teacher_mask.sum()
    plain, _, _ = collect_rollout(env, model, env.reset(seed=5), 4, cfg.max_turn,
                                  torch.Generator().manual_seed(0))
    assert plain.teacher_mask is None


def test_the_teachers_margin_and_true_paths_reach_its_labels(monkeypatch):
    """The same rollout (the teacher never changes what is executed) labelled by three
    teachers.  A margin only widens what counts as a touch, so it labels every step the plain
    teacher does and more; true paths label other steps (obstacles swerve around each other).
    Then the Trainer's teacher, whose settings must reach the filter."""
    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=12, num_obstacles=20)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()

    def rollout(**teacher):
        env = BatchedNavEnv(cfg, 2, seed=5)
        return collect_rollout(env, model, env.reset(seed=5), 40, cfg.max_turn,
                               torch.Generator().manual_seed(0), teacher_horizon=12, **teacher)[0]

    plain = rollout()
    wide = rollout(teacher_margin=0.05)
    true = rollout(teacher_true_paths=True)
    assert torch.equal(wide.raw, plain.raw) and torch.equal(true.raw, plain.raw)
    assert not (plain.teacher_mask & ~wide.teacher_mask).any()
    assert wide.teacher_mask.sum() > plain.teacher_mask.sum()
    assert not torch.equal(true.teacher_mask, plain.teacher_mask)
    assert not (true.teacher_mask & ~true.valid.bool()).any()
    # the trainer passes the config's settings on to the filter
    import policies.trainer as trainer_module
    from policies.config import RunConfig
    seen_settings = []

    def recording(env, speed, turn, horizon, margin=0.0, true_paths=False, robots="none",
                  until_arrival=False, grid=(5, 9), side="nearest"):
        seen_settings.append((horizon, margin, true_paths, robots, until_arrival, grid, side))
        return filter_env_commands(env, speed, turn, horizon, margin, true_paths, robots,
                                   until_arrival, grid, side)

    monkeypatch.setattr(trainer_module, "filter_env_commands", recording)
    trainer = trainer_module.Trainer(
        cfg, ModelConfig(hidden=16),
        MEPPOConfig(teacher_weight=1.0, teacher_horizon=12, teacher_margin=0.05,
                    teacher_prediction="true", teacher_robots="parked",
                    teacher_until="arrival", teacher_grid="9x25", teacher_side="behind"),
        RunConfig(num_envs=2, steps_per_update=8, total_steps=16, seed=0))
    trainer.train_update()
    assert set(seen_settings) == {(12, 0.05, True, "parked", True, (9, 25), "behind")}


def test_until_arrival_keeps_a_command_onto_a_free_target_before_an_obstacles_path():
    """A robot 2 steps from a free target, an obstacle crossing its line 0.2 m beyond it 6
    steps on: over the whole horizon the filter turns the robot away from its target; held
    until arrival it keeps the command, since the env parks the robot first.  A claimed
    target does not park it, so there the command is replaced either way."""
    import dataclasses

    pos, theta, active = np.zeros((1, 1, 2)), np.zeros((1, 1)), np.ones((1, 1), bool)
    opos, ovel = np.array([[[0.35, -0.3]]]), np.array([[[0.0, 0.2]]])
    paths = constant_velocity_paths(opos, ovel, KIN.dt, 8)
    kin = dataclasses.replace(KIN, goal_distance=0.1)
    args = (pos, theta, active, np.full((1, 1), 0.2), np.zeros((1, 1)), opos, paths,
            np.full((1, 1), 0.05), kin)
    target = np.array([[[0.15, 0.0]]])
    replaced = {
        name: bool(safer_commands(*args, targets=where)[2][0, 0])
        for name, where in (("horizon", None), ("free", (target, np.array([[True]]))),
                            ("claimed", (target, np.array([[False]]))))}
    assert replaced == {"horizon": True, "free": False, "claimed": True}
    with pytest.raises(ValueError, match="goal_distance"):
        safer_commands(*args[:-1], KIN, targets=(target, np.array([[True]])))


def test_teacher_envs_run_the_deterministic_policy_and_leave_the_sampled_envs_as_they_were():
    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=12, num_obstacles=20)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()

    def rollout(teacher_envs: int):
        env = BatchedNavEnv(cfg, 3, seed=5)
        return collect_rollout(env, model, env.reset(seed=5), 40, cfg.max_turn,
                               torch.Generator().manual_seed(0), teacher_horizon=8,
                               teacher_envs=teacher_envs)

    plain, _, _ = rollout(0)
    mixed, _, _ = rollout(1)
    assert plain.teacher_valid is None
    # the sampled envs: the same draws, the same states, the same PPO samples (for the first
    # steps: later, a batch padded to another neighbour count rounds differently and the envs
    # drift apart)
    early = slice(0, 12)
    assert torch.allclose(mixed.raw[early, 1:], plain.raw[early, 1:], atol=1e-4)
    assert torch.equal(mixed.valid[early, 1:], plain.valid[early, 1:])
    assert torch.equal(mixed.teacher_mask[early, 1:], plain.teacher_mask[early, 1:])
    # the teacher's env: executed deterministically, labelled, no PPO sample
    front = mixed.teacher_valid[:, 0].bool()
    assert not mixed.valid[:, 0].any() and front.any()
    assert not torch.equal(mixed.raw[:, 0], plain.raw[:, 0])
    deterministic = mixed.obs.map(lambda x: x[:, 0])
    with torch.no_grad():
        from policies.model import batched_forward
        again = batched_forward(model, deterministic, deterministic=True)
    assert torch.allclose(mixed.raw[:, 0][front], again.raw[front], atol=1e-5)
    assert torch.equal(mixed.target[:, 0][front], again.target[front])
    assert mixed.teacher_mask[:, 0].any()


def test_the_teacher_envs_episodes_are_not_in_the_stats():
    cfg = ScenarioConfig.builtin("square_crossing").replace(max_steps=10)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()

    def outcomes(teacher_envs: int) -> list:
        env = BatchedNavEnv(cfg, 2, seed=1)
        _, stats, _ = collect_rollout(env, model, env.reset(seed=1), 40, cfg.max_turn,
                                      torch.Generator().manual_seed(0), teacher_horizon=8,
                                      teacher_envs=teacher_envs)
        return stats.outcomes

    assert len(outcomes(0)) >= 8  # at most 10 steps an episode: 4 or more per env
    assert 4 <= len(outcomes(1)) < len(outcomes(0))
    assert outcomes(2) == []  # every env the teacher's: no episode counted


def test_teacher_envs_need_the_teacher_and_a_sampled_env():
    with pytest.raises(ValueError, match="teacher_envs needs teacher_weight"):
        MEPPOConfig(teacher_envs=1)
    env = BatchedNavEnv(ScenarioConfig.builtin("square_crossing"), 2, seed=0)
    with pytest.raises(ValueError, match="teacher_envs needs teacher_horizon"):
        collect_rollout(env, HRMRNavi(ModelConfig(hidden=16)), env.reset(seed=0), 2, 1.0,
                        torch.Generator(), teacher_envs=1)
    from policies.config import RunConfig
    from policies.trainer import Trainer
    with pytest.raises(ValueError, match="leaves no sampled env"):
        Trainer(ScenarioConfig.builtin("square_crossing"), ModelConfig(hidden=16),
                MEPPOConfig(teacher_weight=1.0, teacher_envs=2), RunConfig(num_envs=2))


@pytest.mark.parametrize("kwargs", [{"teacher_weight": -1.0}, {"teacher_weight": math.nan},
                                    {"teacher_horizon": 0}, {"teacher_horizon": 33},
                                    {"teacher_robots": "some"}, {"teacher_envs": -1},
                                    {"teacher_margin": -0.01}, {"teacher_margin": math.inf},
                                    {"teacher_prediction": "linear"},
                                    {"teacher_space": "tanh"}, {"teacher_until": "never"},
                                    {"teacher_grid": "4x8"}, {"teacher_grid": "9"}])
def test_bad_teacher_settings_are_refused(kwargs):
    with pytest.raises(ValueError, match="teacher_"):
        MEPPOConfig(**kwargs)


def test_eval_runs_a_policy_behind_the_filter(tmp_path):
    from hrmr_nodes.cli import main

    out = tmp_path / "eval.json"
    assert main(["eval", "--policy", "orca", "--scenario", "scalability", "--robots", "12",
                 "--episodes", "2", "--seed", "777", "--safety-filter", "8", "--filter-robots",
                 "parked", "--no-progress", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["safety_filter"] == 8 and len(result["records"]) == 2
    assert result["filter_robots"] == "parked" and result["filter_until"] == "horizon"
    assert main(["eval", "--policy", "orca", "--scenario", "scalability", "--robots", "12",
                 "--episodes", "2", "--seed", "777", "--safety-filter", "8", "--filter-until",
                 "arrival", "--no-progress", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["filter_until"] == "arrival"


def test_the_longest_look_ahead_is_the_simulators_obstacle_rows_ahead():
    from policies.safety_filter import MAX_HORIZON
    from sim_node.env import OBSTACLE_ROWS_AHEAD

    assert MAX_HORIZON == OBSTACLE_ROWS_AHEAD


def _two_robots(parked_robots: str = "obstacle") -> BatchedNavEnv:
    """One env, no obstacles, robot 0 at the origin heading +x, robot 1 0.4 m ahead of it."""
    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=2, num_obstacles=0,
                                                        parked_robots=parked_robots)
    env = BatchedNavEnv(cfg, 1, seed=0, auto_reset=False)
    env.reset(0)
    env.pos[0] = [[0.0, 0.0], [0.4, 0.0]]
    env.theta[0] = [0.0, np.pi]
    env.vel[0] = 0.0
    return env


def _robot0_replaced(env, robots: str) -> bool:
    full = np.full((1, 2), env.config.v_pref)
    return bool(filter_env_commands(env, full, np.zeros((1, 2)), 8, robots=robots)[2][0, 0])


def test_a_robot_parked_ahead_is_avoided_only_when_the_filter_is_given_the_parked_robots():
    env = _two_robots()
    env.active[0, 1], env.arrived[0, 1] = False, True
    assert not _robot0_replaced(env, "none")
    assert _robot0_replaced(env, "parked") and _robot0_replaced(env, "all")
    speed, turn, _ = filter_env_commands(env, np.full((1, 2), env.config.v_pref),
                                         np.zeros((1, 2)), 8, robots="parked")
    heading = env.theta[0, 0] + turn[0, 0]
    for k in range(1, 9):  # the replacement stays clear of the parked disc over the horizon
        at = speed[0, 0] * k * env.config.dt * np.array([np.cos(heading), np.sin(heading)])
        assert np.linalg.norm(at - env.pos[0, 1]) >= 2 * env.config.robot_radius
    # where parked robots leave the arena they are not there to avoid
    gone = _two_robots(parked_robots="removed")
    gone.active[0, 1], gone.arrived[0, 1] = False, True
    assert not _robot0_replaced(gone, "parked")


def test_a_moving_robot_is_avoided_only_with_all_robots_and_a_robot_never_avoids_itself():
    env = _two_robots()
    env.vel[0, 1] = [-env.config.v_pref, 0.0]  # robot 1 drives at robot 0
    assert not _robot0_replaced(env, "parked")
    assert _robot0_replaced(env, "all")
    env.vel[0, 1] = [0.0, 0.0]
    env.pos[0, 1] = [0.0, 3.0]  # far away and standing: nothing but itself within range
    assert not _robot0_replaced(env, "all")


def test_bad_filter_robots_are_refused():
    env = _two_robots()
    with pytest.raises(ValueError, match="robots must be one of"):
        filter_env_commands(env, np.zeros((1, 2)), np.zeros((1, 2)), 8, robots="moving")


@pytest.mark.parametrize("robots,until_arrival", [("none", False), ("parked", False),
                                                   ("all", False), ("all", True)])
def test_one_robots_observation_gives_the_commands_the_whole_env_gives(robots, until_arrival):
    """The ROS robot node filters its own command from its Observation alone
    (`filter_observed_command`): the same commands as `filter_env_commands` on the env, with
    the lines held over the whole horizon or until a free target."""
    from policies.safety_filter import filter_observed_command

    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=12, num_obstacles=10)
    env = BatchedNavEnv(cfg, 2, seed=7, auto_reset=False)
    env.reset(7)
    kin = Kinematics(cfg.robot_radius, cfg.v_pref, cfg.max_turn, cfg.dt, np.inf, cfg.d_min)
    rng = np.random.default_rng(1)
    compared = replaced_any = spared = 0
    for _ in range(40):
        speed = rng.uniform(0, cfg.v_pref, (2, 12))
        turn = rng.uniform(-cfg.max_turn, cfg.max_turn, (2, 12))
        want_speed, want_turn, want = filter_env_commands(env, speed, turn, 8, robots=robots,
                                                          until_arrival=until_arrival)
        if until_arrival:  # commands the whole horizon would replace and arrival spares
            spared += int((filter_env_commands(env, speed, turn, 8, robots=robots)[2]
                           & ~want).sum())
        opos, ovel, orad = env.obstacle_state()
        for b, i in zip(*np.nonzero(env.active & env.running[:, None]), strict=True):
            near_o = np.linalg.norm(opos[b] - env.pos[b, i], axis=-1) < cfg.detection_range
            others = (np.arange(12) != i) & (env.active[b] | env.arrived[b]) & (
                np.linalg.norm(env.pos[b] - env.pos[b, i], axis=-1) < cfg.detection_range)
            got = filter_observed_command(
                speed[b, i], turn[b, i], {"position": env.pos[b, i], "heading": env.theta[b, i]},
                kin, np.column_stack([opos[b], ovel[b], orad[b]])[near_o],
                np.column_stack([env.pos[b], env.vel[b], env.theta[b],
                                 np.full(12, cfg.robot_radius)])[others],
                env.arrived[b][others], env.active[b][others], 8, robots,
                (env.targets[b], env.claimed_by[b] < 0) if until_arrival else None)
            assert got[2] == want[b, i]
            assert got[0] == pytest.approx(want_speed[b, i]) and got[1] == pytest.approx(
                want_turn[b, i])
            compared += 1
            replaced_any += int(got[2])
        env.step(speed, turn, np.zeros((2, 12), np.int64))
    assert compared > 100 and replaced_any > 0
    assert spared > 0 or not until_arrival  # the case exercises the lines' end


def _random_steps(env_seed: int, command_seed: int, steps: int = 20):
    """20 steps of 8 scalability envs (20 robots, 10 obstacles) under random commands: at each,
    the env, its kinematics, the commands, the obstacles (positions, radii, 8-step straight
    paths) and the active robots; the env steps on once the caller is done with them."""
    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=20, num_obstacles=10)
    env = BatchedNavEnv(cfg, 8, seed=env_seed, auto_reset=False)
    env.reset(env_seed)
    kin = Kinematics.of(cfg)
    rng = np.random.default_rng(command_seed)
    for _ in range(steps):
        speed = rng.uniform(0, cfg.v_pref, (8, 20))
        turn = rng.uniform(-cfg.max_turn, cfg.max_turn, (8, 20))
        opos, ovel, orad = env.obstacle_state()
        paths = constant_velocity_paths(opos, ovel, kin.dt, 8)
        yield env, kin, speed, turn, opos, orad, paths, env.active & env.running[:, None]
        env.step(speed, turn, np.zeros((8, 20), np.int64))


def test_the_grid_for_the_unsafe_robots_only_gives_what_the_grid_for_every_robot_gives():
    """`safer_commands` searches the grid only where a robot's own command is unsafe; the
    reference here searches it for every robot at once and applies the same rule."""
    from policies.safety_filter import candidate_grid, first_touch

    replaced_total = 0
    for env, kin, speed, turn, opos, orad, paths, active in _random_steps(3, 0):
        got = safer_commands(env.pos, env.theta, active, speed, turn, opos, paths, orad, kin)
        grid_speed, grid_turn = candidate_grid(kin)
        all_speed = np.concatenate([speed[..., None], np.broadcast_to(
            grid_speed, (8, 20, len(grid_speed)))], -1)
        all_turn = np.concatenate([turn[..., None], np.broadcast_to(
            grid_turn, (8, 20, len(grid_turn)))], -1)
        heading = env.theta[..., None] + all_turn
        vel = all_speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        seen = np.linalg.norm(env.pos[:, :, None] - opos[:, None], axis=-1) < kin.detection_range
        first = first_touch(env.pos, vel, paths, orad, seen, kin.robot_radius, kin.dt, 0.0)
        longest = first[..., 1:].max(axis=-1)
        deviation = np.linalg.norm(vel[..., 1:, :] - vel[..., :1, :], axis=-1)
        choice = np.argmin(np.where(first[..., 1:] == longest[..., None], deviation, np.inf), -1)
        want = active & (first[..., 0] <= 8) & (longest > first[..., 0])
        np.testing.assert_array_equal(got[2], want)
        np.testing.assert_allclose(got[0], np.where(want, grid_speed[choice], speed))
        np.testing.assert_allclose(got[1], np.where(want, grid_turn[choice], turn))
        replaced_total += int(want.sum())
    assert replaced_total > 0


def _filter_side(obstacle_xy, obstacle_vel, side, turn=0.0):
    pos, opos = np.zeros((1, 1, 2)), np.asarray(obstacle_xy, float)[None]
    paths = constant_velocity_paths(opos, np.asarray(obstacle_vel, float)[None], KIN.dt, 12)
    return safer_commands(pos, np.zeros((1, 1)), np.ones((1, 1), bool), np.full((1, 1), 0.2),
                          np.full((1, 1), turn), opos, paths, np.full((1, 1), 0.05), KIN,
                          side=side)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_behind_turns_towards_where_a_crossing_obstacle_comes_from(direction):
    """An obstacle crossing ahead from the right (direction 1: moving to the robot's left), or
    from the left, and a command that leans the way it goes: the nearest safe command passes
    in front of it, "behind" turns the way it came from, and stays clear as long."""
    xy, vel = [[0.35, -0.25 * direction]], [[0.0, 0.15 * direction]]
    own = 0.2 * direction
    near_speed, near_turn, near_replaced = _filter_side(xy, vel, "nearest", own)
    speed, turn, replaced = _filter_side(xy, vel, "behind", own)
    assert near_replaced[0, 0] and replaced[0, 0]
    assert near_turn[0, 0] * direction > own * direction
    assert turn[0, 0] * direction < 0.0

    def clear(s, t):
        v = s * np.array([np.cos(t), np.sin(t)])
        k = np.arange(1, 13)[:, None] * KIN.dt
        gap = np.linalg.norm(v * k - (np.array(xy[0]) + np.array(vel[0]) * k), axis=-1) - 0.1
        return int(np.argmax(gap < 0)) if (gap < 0).any() else 13

    assert clear(speed[0, 0], turn[0, 0]) == clear(near_speed[0, 0], near_turn[0, 0])


def test_behind_passes_an_obstacle_coming_head_on_to_its_right_and_a_bad_side_is_refused():
    """Head-on, with a command leaning left: the nearest safe command goes left, "behind"
    keeps to the right."""
    near = _filter_side([[0.5, 0.0]], [[-0.2, 0.0]], "nearest", 0.1)
    speed, turn, replaced = _filter_side([[0.5, 0.0]], [[-0.2, 0.0]], "behind", 0.1)
    assert near[2][0, 0] and near[1][0, 0] > 0.1
    assert replaced[0, 0] and turn[0, 0] < 0.0 and speed[0, 0] > 0.0
    with pytest.raises(ValueError, match="side must be one of"):
        _filter_side([[0.5, 0.02]], [[-0.2, 0.0]], "left")
    with pytest.raises(ValueError, match="teacher_side must be one of"):
        MEPPOConfig(teacher_weight=1.0, teacher_side="left")


def test_the_filtered_controller_holds_its_lines_until_arrival_when_asked():
    """Robot 0 one step from a free target, robot 1 parked 0.3 m beyond it: the filter over
    the whole horizon turns robot 0 off its target; held until arrival it lets it drive on,
    since the env parks it on the target before the parked robot is reached."""
    from policies.safety_filter import SafetyFilteredController

    class Straight:
        def reset(self, env):
            pass

        def act(self, env, obs):
            return (np.full((1, 2), env.config.v_pref), np.zeros((1, 2)),
                    np.zeros((1, 2), np.int64))

    replaced = {}
    for until_arrival in (False, True):
        env = _two_robots()
        env.active[0, 1], env.arrived[0, 1] = False, True
        env.targets[0] = [[0.1, 0.0], [0.4, 0.0]]
        env.claimed_by[0] = [-1, 1]
        shield = SafetyFilteredController(Straight(), 8, robots="parked",
                                          until_arrival=until_arrival)
        speed, turn, _ = shield.act(env, None)
        replaced[until_arrival] = shield.replaced
        assert shield.decisions == 1
        if until_arrival:
            assert speed[0, 0] == env.config.v_pref and turn[0, 0] == 0.0
    assert replaced == {False: 1, True: 0}
    # the robot node's path, from what robot 0 observes: the same two answers
    from policies.safety_filter import filter_observed_command

    cfg = env.config
    kin = Kinematics(cfg.robot_radius, cfg.v_pref, cfg.max_turn, cfg.dt, np.inf, cfg.d_min)
    observed = dict(ego={"position": np.zeros(2), "heading": 0.0}, kin=kin,
                    obstacles=np.zeros((0, 5)), robots=np.array([[0.4, 0, 0, 0, np.pi, 0.05]]),
                    parked=np.array([True]), moving=np.array([False]), horizon=8,
                    robots_choice="parked")
    free = (env.targets[0], np.array([True, False]))
    assert filter_observed_command(cfg.v_pref, 0.0, **observed)[2]
    assert filter_observed_command(cfg.v_pref, 0.0, **observed, targets=free) == (
        cfg.v_pref, 0.0, False)


@pytest.mark.parametrize("text, message", [("9", "SPEEDSxTURNS"), ("ax9", "SPEEDSxTURNS"),
                                           ("1x9", "2 to 65 speeds"), ("66x9", "2 to 65"),
                                           ("5x8", "odd number"), ("5x0", "odd number"),
                                           ("5x67", "odd number")])
def test_a_bad_grid_is_refused_by_what_is_wrong(text, message):
    from policies.safety_filter import parse_grid

    with pytest.raises(ValueError, match=message):
        parse_grid(text)


def test_the_grid_has_standing_still_and_every_speed_by_every_heading_change():
    from policies.safety_filter import DEFAULT_GRID, candidate_grid, grid_name, parse_grid

    assert parse_grid("9X25") == (9, 25) and grid_name(DEFAULT_GRID) == "5x9"
    speed, turn = candidate_grid(KIN, (9, 25))
    assert len(speed) == len(turn) == 1 + 8 * 25
    assert speed[0] == 0.0 and turn[0] == 0.0 and speed.max() == pytest.approx(KIN.v_pref)
    assert np.unique(np.round(speed[1:] / KIN.v_pref, 9)).tolist() == pytest.approx(
        [k / 8 for k in range(1, 9)])
    assert abs(turn).max() == pytest.approx(KIN.max_turn) and 0.0 in turn[1:]


def test_a_finer_grid_that_holds_the_default_replaces_no_worse_and_nearer():
    """9x25 holds every point of 5x9, so wherever a robot's command is unsafe the finer grid's
    choice stays clear at least as long, and where as long, lies no farther from the robot's
    own command; on random commands it picks other commands, mostly nearer ones."""
    from policies.safety_filter import first_touch

    replaced = nearer = 0
    for env, kin, speed, turn, opos, orad, paths, active in _random_steps(4, 1):
        args = (env.pos, env.theta, active, speed, turn, opos, paths, orad, kin)
        coarse = safer_commands(*args)
        fine = safer_commands(*args, grid=(9, 25))
        seen = np.linalg.norm(env.pos[:, :, None] - opos[:, None], axis=-1) < kin.detection_range

        own = np.stack([speed * np.cos(env.theta + turn), speed * np.sin(env.theta + turn)], -1)
        clear, deviation = [], []
        for new_speed, new_turn, _ in (coarse, fine):
            vel = np.stack([new_speed * np.cos(env.theta + new_turn),
                            new_speed * np.sin(env.theta + new_turn)], -1)
            clear.append(first_touch(env.pos, vel[:, :, None], paths, orad, seen,
                                     kin.robot_radius, kin.dt, 0.0)[..., 0])
            deviation.append(np.linalg.norm(vel - own, axis=-1))
        (c_clear, f_clear), (c_dev, f_dev) = clear, deviation
        both = coarse[2]
        assert not (coarse[2] & ~fine[2]).any()  # unsafe is unsafe whatever the grid
        assert (f_clear[both] >= c_clear[both]).all()
        tie = both & (f_clear == c_clear)
        assert (f_dev[tie] <= c_dev[tie] + 1e-12).all()
        replaced += int(both.sum())
        nearer += int((tie & (f_dev < c_dev - 1e-9)).sum())
    assert replaced > 20 and nearer > replaced // 2
