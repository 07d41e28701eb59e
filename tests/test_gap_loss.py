"""The predicted-gap term (`policies.gap_loss`): its gap is the straight lines' closest
approach, its command the one the robot executes, and its gradient opens the gap."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from policies.config import MEPPOConfig
from policies.gap_loss import (
    GapKinematics,
    arrival_time,
    command_velocity,
    gap_loss,
    predicted_gaps,
)
from policies.model import TorchObs, to_env_action
from sim_node.observation import EGO_DIM, OBST_DIM, ROBOT_DIM, TARGET_DIM

KIN = GapKinematics(dt=0.25, max_turn=math.pi / 4, speed_headroom=1.2)
RADIUS, V_PREF = 0.05, 0.2


def _obs(obstacles: list[list[float]], robots: list[list[float]] | None = None,
         targets: list[list[float]] | None = None) -> TorchObs:
    """One robot (B = N = 1) seeing these obstacle rows [dx, dy, vx, vy, radius], robot
    rows [dx, dy, vx, vy, radius, arrived] and target rows [dx, dy, claimed], in its own
    frame (one target far behind it if none are given)."""
    ego = torch.zeros(1, 1, EGO_DIM)
    ego[..., 2], ego[..., 3] = RADIUS, V_PREF
    obst = torch.zeros(1, 1, len(obstacles), OBST_DIM)
    for j, row in enumerate(obstacles):
        obst[0, 0, j, :5] = torch.tensor(row)
        obst[0, 0, j, 5] = math.hypot(row[0], row[1])
    robots = robots or []
    rob = torch.zeros(1, 1, len(robots), ROBOT_DIM)
    for j, row in enumerate(robots):
        rob[0, 0, j, :5] = torch.tensor(row[:5])
        rob[0, 0, j, 6] = row[5]
    targets = targets or [[-5.0, 0.0, 0.0]]
    tgt = torch.zeros(1, 1, len(targets), TARGET_DIM)
    for j, (dx, dy, claimed) in enumerate(targets):
        tgt[0, 0, j, :4] = torch.tensor([dx, dy, math.hypot(dx, dy), claimed])
    return TorchObs(ego=ego, robots=rob, robots_mask=torch.ones(1, 1, len(robots), dtype=bool),
                    obstacles=obst, obstacles_mask=torch.ones(1, 1, len(obstacles), dtype=bool),
                    targets=tgt, targets_mask=torch.ones(1, 1, len(targets), dtype=bool),
                    comm_mask=torch.zeros(1, 1, 1, dtype=bool),
                    active=torch.ones(1, 1, dtype=bool))


def test_command_velocity_is_the_executed_command():
    mean = torch.tensor([[0.3, -0.7], [2.5, 0.4], [-1.0, 1.5]])
    speed, turn = to_env_action(mean, torch.full((3,), V_PREF), KIN.max_turn, KIN.speed_headroom)
    vel = command_velocity(mean, torch.full((3,), V_PREF), KIN)
    torch.testing.assert_close(vel, torch.stack([speed * torch.cos(turn),
                                                 speed * torch.sin(turn)], -1))


def test_the_clip_at_v_pref_passes_the_gradient_straight_through():
    """At u0 = 2.5 the speed is clipped at v_pref: its gradient is 0, unless straight through
    (what lets the gap term slow a robot at full speed); the value is the clipped one."""
    grads = {}
    for straight in (False, True):
        raw = torch.tensor([[2.5, 0.0]], requires_grad=True)
        speed, _ = to_env_action(raw, torch.tensor([V_PREF]), KIN.max_turn, KIN.speed_headroom,
                                 straight_through=straight)
        assert float(speed.detach()) == pytest.approx(V_PREF)
        speed.sum().backward()
        grads[straight] = float(raw.grad[0, 0])
    assert grads[False] == 0.0 and grads[True] > 0.0


def test_the_gap_is_the_closest_approach_of_the_two_straight_lines():
    """Against the gap sampled densely along both lines, over steps 1..horizon."""
    obs = _obs([[0.6, 0.1, -0.15, 0.0, 0.1], [0.3, -0.4, 0.0, 0.2, 0.08],
                [-0.5, 0.0, -0.1, 0.0, 0.1]])  # head-on; crossing; moving away behind
    mean = torch.tensor([[[0.8, 0.2]]])
    gap, mask = predicted_gaps(mean, obs, KIN, horizon=12)
    own = command_velocity(mean, obs.ego[..., 3], KIN)[0, 0]
    t = torch.linspace(KIN.dt, 12 * KIN.dt, 20001)
    for j in range(3):
        p, v, r = obs.obstacles[0, 0, j, :2], obs.obstacles[0, 0, j, 2:4], obs.obstacles[0, 0, j, 4]
        sampled = (p + (v - own) * t[:, None]).norm(dim=-1).min() - RADIUS - r
        assert float(gap[0, 0, j]) == pytest.approx(float(sampled), abs=1e-4)
    assert bool(mask.all())
    # the one behind, moving away, is nearest at the first step, as far as it ever gets
    assert float(gap[0, 0, 2]) > 0.25


def test_its_gradient_opens_a_predicted_contact_and_spares_a_safe_command():
    """Head-on with an obstacle 0.5 m ahead: charged, and a step against the gradient
    (turning away, slowing) opens the gap; the same obstacle behind the robot is free."""
    mean = torch.tensor([[[1.0, 0.0]]], requires_grad=True)
    ahead = _obs([[0.5, 0.02, -0.1, 0.0, 0.05]])
    loss = gap_loss(mean, ahead, ahead.active, KIN, horizon=12, margin=0.05)
    assert float(loss.detach()) > 0.1
    loss.backward()
    stepped = (mean - 2.0 * mean.grad).detach()
    before = float(predicted_gaps(mean.detach(), ahead, KIN, 12)[0][0, 0, 0])
    after = float(predicted_gaps(stepped, ahead, KIN, 12)[0][0, 0, 0])
    assert after > before
    assert float(gap_loss(stepped, ahead, ahead.active, KIN, 12, 0.05)) < float(loss.detach())
    mean = mean.detach()
    behind = _obs([[-0.5, 0.02, -0.1, 0.0, 0.05]])
    assert float(gap_loss(mean, behind, behind.active, KIN, 12, 0.05)) == 0.0
    idle = _obs([[0.5, 0.02, -0.1, 0.0, 0.05]])
    idle.active[:] = False  # only valid robot-steps are charged
    assert float(gap_loss(mean, idle, idle.active, KIN, 12, 0.05)) == 0.0


def test_robots_it_avoids_are_the_ones_asked_for():
    """A parked robot 0.3 m ahead (its row's velocity ignored: it stands) and a moving one
    coming head-on: none avoids neither, parked the first, all both."""
    mean = torch.tensor([[[1.0, 0.0]]])
    obs = _obs([], robots=[[0.3, 0.0, 0.5, 0.0, 0.05, 1.0], [0.6, 0.05, -0.2, 0.0, 0.05, 0.0]])
    gaps = {}
    for robots in ("none", "parked", "all"):
        gap, mask = predicted_gaps(mean, obs, KIN, 12, robots)
        gaps[robots] = (gap[0, 0][mask[0, 0]] < 0.05).tolist()
    assert gaps == {"none": [], "parked": [True], "all": [True, True]}


def test_max_charges_a_command_for_its_worst_contact_only():
    """Two obstacles coming head-on, one nearer the line than the other: the sum charges both,
    max only the worse, and its gradient is the one that obstacle alone would give."""
    worse, milder = [0.5, 0.02, -0.1, 0.0, 0.05], [0.45, -0.12, -0.1, 0.0, 0.05]
    both = _obs([worse, milder])
    parts = {}
    for rows in ([worse], [milder]):
        alone = _obs(rows)
        parts[len(parts)] = float(gap_loss(torch.tensor([[[1.0, 0.0]]]), alone, alone.active,
                                           KIN, 12, 0.05))
    assert parts[0] > parts[1] > 0.0
    grads = {}
    for reduce, obs in (("sum", both), ("max", both), ("alone", _obs([worse]))):
        mean = torch.tensor([[[1.0, 0.0]]], requires_grad=True)
        loss = gap_loss(mean, obs, obs.active, KIN, 12, 0.05,
                        reduce="sum" if reduce == "alone" else reduce)
        loss.backward()
        grads[reduce] = (float(loss.detach()), mean.grad.clone())
    assert grads["sum"][0] == pytest.approx(parts[0] + parts[1])
    assert grads["max"][0] == pytest.approx(parts[0])
    torch.testing.assert_close(grads["max"][1], grads["alone"][1])
    assert not torch.allclose(grads["sum"][1], grads["max"][1])
    with pytest.raises(ValueError, match="reduce must be one of"):
        gap_loss(torch.zeros(1, 1, 2), both, both.active, KIN, 12, 0.05, reduce="mean")


def test_linear_decay_weighs_a_contact_by_how_soon_it_comes():
    """The same head-on contact met after 1 and after 10 steps (the obstacle nearer or
    further): alike without decay; with it each is its shortfall times 1 - (t* - dt) / (12 dt),
    so the near one weighs about 1 and the far one about a quarter."""
    mean = torch.tensor([[[1.0, 0.0]]])
    own = float(command_velocity(mean, torch.tensor([[V_PREF]]), KIN)[0, 0, 0])
    charged = {}
    for steps in (1, 10):
        x = (own + 0.1) * steps * KIN.dt  # the obstacle closes at own + 0.1 m/s
        obs = _obs([[x, 0.0, -0.1, 0.0, 0.05]])
        gap, _, t_star = predicted_gaps(mean, obs, KIN, 12, with_time=True)
        assert float(t_star) == pytest.approx(steps * KIN.dt)
        flat = float(gap_loss(mean, obs, obs.active, KIN, 12, 0.05))
        linear = float(gap_loss(mean, obs, obs.active, KIN, 12, 0.05, decay="linear"))
        assert flat == pytest.approx(0.05 - float(gap)) and flat > 0.1
        charged[steps] = linear / flat
    assert charged[1] == pytest.approx(1.0)
    assert charged[10] == pytest.approx(1.0 - 9 / 12)
    with pytest.raises(ValueError, match="decay must be one of"):
        gap_loss(mean, obs, obs.active, KIN, 12, 0.05, decay="cubic")


def test_the_update_charges_as_the_config_reduces():
    """The update logs the term as gap_loss over the rollout with the config's reduce and
    decay."""
    from policies.meppo import update
    from policies.model import batched_forward

    logged, direct = {}, {}
    for reduce, decay in (("sum", "none"), ("max", "none"), ("sum", "linear")):
        trainer, rollout, kin = _rollout(1.0)
        cfg = dataclasses.replace(trainer.meppo_config, epochs=1, gap_reduce=reduce,
                                  gap_decay=decay)
        flat = rollout.obs.map(lambda x: x.reshape(-1, *x.shape[2:]))
        valid = rollout.valid.reshape(-1, *rollout.valid.shape[2:])
        with torch.no_grad():
            direct[reduce, decay] = float(gap_loss(
                batched_forward(trainer.model, flat).mean, flat, valid, kin, 12, 0.05,
                reduce=reduce, decay=decay))
        logged[reduce, decay] = float(update(
            trainer.model, trainer.optimizer, rollout, cfg, 0.01,
            torch.Generator().manual_seed(0), kinematics=kin)["gap"])
    assert direct["sum", "none"] > direct["max", "none"] > 0.0, direct
    assert direct["sum", "none"] > direct["sum", "linear"] > 0.0, direct
    for reduce in logged:
        assert logged[reduce] == pytest.approx(direct[reduce], rel=1e-4), (logged, direct)


@pytest.mark.parametrize("field, value, message", [
    ("gap_weight", -1.0, "gap_weight must be a number >= 0"),
    ("gap_weight", math.nan, "gap_weight must be a number >= 0"),
    ("gap_horizon", 0, "gap_horizon must be 1 to 32 steps"),
    ("gap_margin", math.inf, "gap_margin must be a number >= 0"),
    ("gap_robots", "some", "gap_robots must be one of"),
    ("gap_until", "never", "gap_until must be one of"),
    ("gap_reduce", "mean", "gap_reduce must be one of"),
    ("gap_decay", "cubic", "gap_decay must be one of"),
    ("gap_decay", "linear", "gap_decay needs gap_weight > 0"),
    ("gap_reduce", "max", "gap_reduce needs gap_weight > 0"),
    ("gap_max_robots", -1, "gap_max_robots must be >= 0"),
    ("gap_max_robots", 12, "gap_max_robots needs gap_weight > 0"),
])
def test_its_settings_are_checked(field, value, message):
    with pytest.raises(ValueError, match=message):
        MEPPOConfig(**{field: value})


def _rollout(gap_weight: float):
    """A small model's rollout among moving obstacles (5 robots, 5 obstacles)."""
    from policies.config import ModelConfig, RunConfig
    from policies.trainer import Trainer, collect_rollout
    from sim_node import ScenarioConfig

    torch.manual_seed(0)
    scenario = ScenarioConfig.builtin("square_crossing").replace(num_robots=5, num_obstacles=5)
    cfg = MEPPOConfig(epochs=4, minibatches=1, gap_weight=gap_weight)
    trainer = Trainer(scenario, ModelConfig(hidden=16), cfg,
                      RunConfig(num_envs=4, steps_per_update=40, seed=3, threads=1))
    env = trainer._env_for(trainer.counts_at(0))
    rollout = collect_rollout(env, trainer.model, env.reset(seed=3), 40, scenario.max_turn,
                              trainer.generator, cfg.gamma)[0]
    kin = GapKinematics(scenario.dt, scenario.max_turn, trainer.model.config.speed_headroom)
    return trainer, rollout, kin


def test_the_update_with_the_term_opens_the_predicted_gaps():
    """Six MEPPO updates on one rollout, with the term weighted 100 and without it: with it
    the term over the rollout's own observations falls (by a fifth here; a network of 16
    units moves its commands slowly), without it it does not; the update reports it."""
    from policies.meppo import update
    from policies.model import batched_forward

    terms, stats = {}, {}
    for weight in (0.0, 100.0):
        trainer, rollout, kin = _rollout(weight)
        for group in trainer.optimizer.param_groups:
            group["lr"] = 1e-2
        flat = rollout.obs.map(lambda x: x.reshape(-1, *x.shape[2:]))
        valid = rollout.valid.reshape(-1, *rollout.valid.shape[2:])
        for _ in range(6):
            stats[weight] = update(trainer.model, trainer.optimizer, rollout,
                                   trainer.meppo_config, 0.01, torch.Generator().manual_seed(0),
                                   kinematics=kin)
        with torch.no_grad():
            mean = batched_forward(trainer.model, flat).mean
        terms[weight] = float(gap_loss(mean, flat, valid, kin, 12, 0.05))
    assert terms[100.0] < 0.9 * terms[0.0], terms
    assert stats[100.0]["gap"] > 0.0 and stats[0.0]["gap"] == 0.0
    with pytest.raises(ValueError, match="needs the scenario's kinematics"):
        update(trainer.model, trainer.optimizer, rollout, trainer.meppo_config, 0.01,
               torch.Generator().manual_seed(0))


def test_the_term_is_left_out_of_the_updates_of_larger_crowds_when_asked():
    """A curriculum of 5 robots, then 8: with gap_max_robots 5 the term is taken in the first
    update and left out of the second; without the limit it is taken in both."""
    from policies.config import ModelConfig, RunConfig
    from policies.trainer import Trainer
    from sim_node import ScenarioConfig

    scenario = ScenarioConfig.builtin("scalability").replace(num_robots=8, num_obstacles=5)
    gaps = {}
    for limit in (0, 5):
        trainer = Trainer(scenario, ModelConfig(hidden=16),
                          MEPPOConfig(epochs=1, minibatches=1, gap_weight=1.0,
                                      gap_max_robots=limit),
                          RunConfig(num_envs=2, steps_per_update=30, total_steps=120, seed=4,
                                    threads=1, curriculum=[(0, 5, 5), (60, 8, 5)]))
        gaps[limit] = [float(trainer.train_update()["gap"]) for _ in range(2)]
    assert all(g > 0.0 for g in gaps[0]), gaps
    assert gaps[5][0] > 0.0 and gaps[5][1] == 0.0, gaps


KIN_ARRIVAL = GapKinematics(dt=KIN.dt, max_turn=KIN.max_turn, speed_headroom=KIN.speed_headroom,
                            goal_distance=0.1)


@pytest.mark.parametrize("target", [[0.5, 0.05], [0.3, -0.09], [0.33, 0.098], [0.4, 0.128],
                                    [0.42, 0.132], [1.2, 0.0], [0.2, 0.3], [-0.4, 0.0]])
def test_the_arrival_time_is_the_first_step_the_env_would_find_the_robot_on_the_target(target):
    """The env claims a free target for a robot within d_min of it after a step
    (`BatchedNavEnv.step`): stepping the held command in dt and testing each step gives the same
    step, or the horizon where none comes: (0.42, 0.132) is a chord of the disc between two
    steps, entered at 2.07 s and left at 2.22 s, so never found on it."""
    obs = _obs([], targets=[[target[0], target[1], 0.0]])
    mean = torch.tensor([[[1.0, 0.1]]])
    own = command_velocity(mean, obs.ego[..., 3], KIN_ARRIVAL)
    got = float(arrival_time(own, obs, KIN_ARRIVAL, horizon=12)[0, 0])
    expected = 12 * KIN.dt
    for k in range(1, 13):
        if float((torch.tensor(target) - own[0, 0] * k * KIN.dt).norm()) < 0.1:
            expected = k * KIN.dt
            break
    assert got == pytest.approx(expected)


def test_until_arrival_spares_the_line_beyond_a_free_target_only():
    """An obstacle crossing the line 0.15 m beyond a target the command drives onto: charged
    over the whole horizon, not until arrival.  With the target claimed (a robot parked
    there), or the obstacle before the target, both charge it alike."""
    crossing = [[0.5, -0.375, 0.0, 0.15, 0.05]]  # at (0.5, 0) after 2.5 s, as the robot is
    mean = torch.tensor([[[2.5, 0.0]]])  # straight on at v_pref, 0.05 m a step: on the target
    # (0.35, 0) after 6 steps (1.5 s)

    def charged(targets, obstacles, until):
        obs = _obs(obstacles, targets=targets)
        gap, _ = predicted_gaps(mean, obs, KIN_ARRIVAL, 12, "none", until_arrival=until)
        return float(gap.min())
    free = [[0.35, 0.0, 0.0]]
    assert charged(free, crossing, False) < 0.0
    assert charged(free, crossing, True) > 0.05
    assert charged([[0.35, 0.0, 1.0]], crossing, True) == pytest.approx(
        charged([[0.35, 0.0, 1.0]], crossing, False))
    before = [[0.2, -0.2, 0.0, 0.2, 0.05]]  # at (0.2, 0) after 1 s, as the robot is
    assert charged(free, before, True) == pytest.approx(charged(free, before, False))
    assert charged(free, before, True) < 0.0
    with pytest.raises(ValueError, match="goal_distance"):
        predicted_gaps(mean, _obs(crossing, targets=free), KIN, 12, "none", until_arrival=True)
