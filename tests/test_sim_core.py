"""Batched core: kinematics, thresholds, claims, rewards (Eq. 11-12), extra time,
reproducibility, RVO2 equivalence of the obstacles."""

from __future__ import annotations

import math

import numpy as np
import pyrvo
import pytest

from sim_node import BatchedNavEnv, ScenarioConfig
from sim_node.config import ConfigError
from sim_node.env import OBSTACLE_ROWS_AHEAD
from sim_node.episodes import (
    NUM_OBSTACLE_GOALS,
    ObstacleStepper,
    obstacle_pref_velocity,
    rollout_obstacles,
    sample_episode,
    static_polygon,
)
from sim_node.observation import EGO_DIM


def hand_env(num_robots=2, num_obstacles=0, **params) -> BatchedNavEnv:
    """One env whose state the test then sets by hand (obstacles parked far away)."""
    cfg = ScenarioConfig.from_dict(
        dict(num_robots=num_robots, num_obstacles=num_obstacles, **params))
    env = BatchedNavEnv(cfg, 1, seed=0, auto_reset=False)
    env.reset(0)
    env.obstacle_traj[:] = 10.0  # far outside the arena
    env.obstacle_traj_vel[:] = 0.0
    env.obstacle_rows_ready[:] = env.config.max_steps  # the whole trajectory is set by hand
    return env


def place(env, pos, theta=None, targets=None):
    env.pos[0] = np.asarray(pos, dtype=float)
    env.start[0] = env.pos[0]
    if theta is not None:
        env.theta[0] = theta
    if targets is not None:
        env.targets[0] = np.asarray(targets, dtype=float)


def test_unicycle_kinematics_and_action_bounds():
    env = hand_env(2)
    place(env, [[0.0, 0.0], [1.0, 1.0]], theta=[0.0, 0.5], targets=[[-1, -1], [-1.2, 1.2]])
    env.active[0, 1] = False  # an inactive robot holds still
    env.step(np.array([[5.0, 0.2]]), np.array([[3.0, 1.0]]), np.array([[0, 1]]))
    dt, v = env.config.dt, env.config.v_pref
    th = math.radians(60)
    assert env.theta[0, 0] == pytest.approx(th)
    np.testing.assert_allclose(env.pos[0, 0], [v * dt * math.cos(th), v * dt * math.sin(th)])
    np.testing.assert_allclose(env.vel[0, 0], [v * math.cos(th), v * math.sin(th)])
    np.testing.assert_allclose(env.pos[0, 1], [1.0, 1.0])
    assert env.theta[0, 1] == 0.5
    # negative speed clips to 0
    before = env.pos.copy()
    env.step(np.array([[-1.0, 0.0]]), np.array([[-9.0, 0.0]]), np.array([[0, 1]]))
    np.testing.assert_allclose(env.pos, before)
    assert env.theta[0, 0] == pytest.approx(0.0)


def test_collision_thresholds_are_strict():
    env = hand_env(2, num_obstacles=1)
    r = env.config.robot_radius
    place(env, [[0.0, 0.0], [2 * r, 0.0]], targets=[[-1, -1], [1, 1]])
    env.obstacle_radius[0] = 0.1
    env.obstacle_traj[0, :, 0] = [0.0, r + 0.1]  # exactly r_r + r_o from robot 0
    res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[0, 1]]))
    assert not res.collided.any() and not res.episode_done[0]
    env.obstacle_traj[0, :, 0] = [0.0, r + 0.1 - 1e-6]
    res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[0, 1]]))
    assert res.collided.tolist() == [[True, False]]
    assert res.episode_done[0] and res.collision[0] and not res.success[0]
    assert res.reward[0, 0] == pytest.approx(env.config.reward.collision + 0.0, abs=0.1)
    assert res.records()[0]["collision_with"] == ["obstacle"]

    env = hand_env(2)
    place(env, [[0.0, 0.0], [2 * r - 1e-6, 0.0]], targets=[[-1, -1], [1, 1]])
    res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[0, 1]]))
    assert res.collided.tolist() == [[True, True]]
    assert res.records()[0]["collision_with"] == ["robot"]

    # a robot driving into one parked on its target: "parked robot", not "robot"
    env = hand_env(2)
    place(env, [[0.0, 0.0], [2 * r + 0.04, 0.0]], theta=[0.0, 0.0],
          targets=[[2 * r + 0.04, 0.0], [1.0, 1.0]])
    res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[1, 0]]))
    assert res.arrived.tolist() == [[False, True]] and not res.episode_done[0]
    res = env.step(np.array([[env.config.v_pref, 0.0]]), np.zeros((1, 2)), np.array([[1, 0]]))
    assert res.collided.tolist() == [[True, False]]
    assert res.records()[0]["collision_with"] == ["parked robot"]


def test_goal_threshold_and_claims_cannot_repeat():
    env = hand_env(2, goal_distance=0.3)
    place(env, [[0.0, 0.0], [0.3, 0.0]], targets=[[0.0, 0.3], [1.0, 1.0]])
    res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[0, 0]]))
    assert not res.arrived.any()  # robot 0 exactly at d_min: no claim
    env.targets[0, 0] = [0.2, 0.0]  # both within d_min; robot 1 nearer (0.1 vs 0.2)
    res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[0, 0]]))
    assert res.arrived.tolist() == [[False, True]]
    assert res.claimed_by.tolist() == [[1, -1]]
    assert env.active.tolist() == [[True, False]]
    res = env.step(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[0, 0]]))
    assert not res.arrived.any() and res.claimed_by.tolist() == [[1, -1]]
    assert res.reward[0, 1] == 0.0  # done robots get nothing


def test_rewards_match_eq_11_12_by_hand():
    env = hand_env(2, num_obstacles=1)
    rw, dt, L = env.config.reward, env.config.dt, env.config.max_steps
    place(env, [[0.0, 0.0], [1.0, 0.0]], theta=[0.0, 0.0], targets=[[1.0, 1.0], [1.05, 0.0]])
    env.obstacle_radius[0] = 0.1
    env.obstacle_traj[0, :, 0] = [0.05, -0.25]  # robot 0 (at 0.05, 0) gap 0.05 < d_disc
    res = env.step(np.array([[0.2, 0.0]]), np.zeros((1, 2)), np.array([[0, 1]]))
    # robot 1 arrives (0.05 from its target) at t = 1: Eq. 11 first case
    assert res.arrived.tolist() == [[False, True]]
    assert res.reward[0, 1] == pytest.approx(rw.arrival - rw.alpha * 1 / L, abs=1e-6)
    # robot 0: -c d_all + beta (mean goal dist before - after) + eta (gap - d_disc)
    d0_prev, d0_now = math.hypot(1, 1), math.hypot(0.95, 1)
    d1 = 0.05
    shaping = -rw.distance_coef * (d0_now + d1) + rw.progress_coef * (
        (d0_prev + d1) / 2 - (d0_now + d1) / 2)
    gap = 0.25 - 0.1 - 0.1
    expected = shaping + rw.discomfort_coef * (gap - rw.discomfort_dist)
    assert res.reward[0, 0] == pytest.approx(expected, abs=1e-6)
    assert env.config.dt == dt


@pytest.mark.parametrize("obstacle_vx, expected", [
    (-0.2, 0.5 * ((0.15 - 0.2) - 0.1)),  # head-on: 0.15 m apart after the 1 s horizon
    (0.3, 0.0),  # moving away faster than the robot: the gap only grows
])
def test_discomfort_horizon_charges_the_gap_ahead(obstacle_vx, expected):
    """A robot driving at an obstacle 0.35 m away (surface to surface), which closes in on
    it: the gap now is outside d_disc, the gap at the closest approach within 1 s is not."""
    rewards = []
    for horizon in (0.0, 1.0):
        env = hand_env(1, num_obstacles=1, reward={"discomfort_horizon": horizon})
        place(env, [[0.0, 0.0]], theta=[0.0], targets=[[-1.0, 1.0]])
        env.obstacle_radius[0] = 0.1
        env.obstacle_traj[0, :, 0] = [0.6, 0.0]
        env.obstacle_traj_vel[0, :, 0] = [obstacle_vx, 0.0]
        res = env.step(np.array([[0.2]]), np.zeros((1, 1)), np.array([[0]]))
        assert not res.collision.any()
        rewards.append(float(res.reward[0, 0]))
    assert rewards[1] - rewards[0] == pytest.approx(expected, abs=1e-6)


def test_discomfort_horizon_is_checked():
    with pytest.raises(ConfigError, match="reward.discomfort_horizon must be a number >= 0"):
        ScenarioConfig.from_dict({"reward": {"discomfort_horizon": -1.0}})


def test_turn_reversal_charges_a_heading_change_against_the_one_before():
    """Two robots turn left, then one turns right and one left again: only the swing back is
    charged, zeta * (w_t * w_(t-1)) / max_turn^2, and a robot's first turn never is."""
    rewards = {}
    for zeta in (0.0, 0.3):
        env = hand_env(2, reward={"turn_reversal": zeta})
        place(env, [[0.0, 0.0], [1.0, 1.0]], theta=[0.0, 0.0], targets=[[-1, -1], [-1.2, 1.2]])
        m = env.config.max_turn
        first = env.step(np.full((1, 2), 0.1), np.array([[m, m / 2]]), np.array([[0, 1]]))
        second = env.step(np.full((1, 2), 0.1), np.array([[-m / 2, m]]), np.array([[0, 1]]))
        rewards[zeta] = (first.reward[0].copy(), second.reward[0].copy())
    (first0, second0), (first1, second1) = rewards[0.0], rewards[0.3]
    np.testing.assert_allclose(first1, first0, atol=1e-12)
    assert second1[0] - second0[0] == pytest.approx(-0.3 * 0.5, abs=1e-9)
    assert second1[1] == pytest.approx(second0[1], abs=1e-12)


def test_turn_reversal_is_checked():
    with pytest.raises(ConfigError, match="reward.turn_reversal must be a number >= 0"):
        ScenarioConfig.from_dict({"reward": {"turn_reversal": float("nan")}})


def test_extra_time_on_a_hand_made_episode():
    env = hand_env(1)
    place(env, [[0.0, 0.0]], theta=[0.0], targets=[[1.02, 0.0]])
    for _ in range(30):
        res = env.step(np.array([[0.2]]), np.zeros((1, 1)), np.zeros((1, 1), int))
        if res.episode_done[0]:
            break
    # 0.05 m per step; d < 0.1 first after 19 steps (0.95 m): t = 4.75 s; straight 1.02/0.2
    assert res.success[0] and res.episode_steps[0] == 19
    assert res.arrival_time[0, 0] == pytest.approx(4.75)
    assert res.extra_time[0] == pytest.approx(4.75 - 1.02 / 0.2)
    (rec,) = res.records()
    assert rec["outcome"] == "success" and rec["extra_time"] == pytest.approx(-0.35)


def test_timeout_and_truncation():
    env = hand_env(1, max_steps=3)
    place(env, [[0.0, 0.0]], targets=[[1.0, 0.0]])
    for _ in range(3):
        res = env.step(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1), int))
    assert res.episode_done[0] and res.truncated[0] and res.timeout[0]
    assert res.robot_done[0, 0] and not env.running[0]


def test_same_episode_whatever_the_batch_size():
    cfg = ScenarioConfig.from_dict({"num_robots": 3, "num_static_obstacles": 1})
    one = BatchedNavEnv(cfg, 1, seed=7, auto_reset=False)
    four = BatchedNavEnv(cfg, 4, seed=7, auto_reset=False)
    four.reset()
    one.reset(episode_ids=[2])
    np.testing.assert_array_equal(one.pos[0], four.pos[2])
    rng = np.random.default_rng(0)
    for _ in range(20):
        s, h, t = four.random_actions(rng)
        r4 = four.step(s, h, t)
        r1 = one.step(s[2:3], h[2:3], t[2:3])
        np.testing.assert_array_equal(r1.reward[0], r4.reward[2])
        np.testing.assert_array_equal(r1.obs.robots[0], r4.obs.robots[2])
    ready = int(one.obstacle_rows_ready[0])
    assert ready == int(four.obstacle_rows_ready[2]) > 0
    np.testing.assert_array_equal(one.obstacle_traj[0, :ready + 1],
                                  four.obstacle_traj[2, :ready + 1])
    other_seed = BatchedNavEnv(cfg, 1, seed=8, auto_reset=False)
    other_seed.reset()
    assert not np.array_equal(other_seed.pos[0], four.pos[0])


def test_auto_reset_loads_the_next_episode():
    cfg = ScenarioConfig.from_dict({"num_robots": 2, "max_steps": 2})
    env = BatchedNavEnv(cfg, 3, seed=1, auto_reset=True)
    env.reset()
    zeros = np.zeros((3, 2))
    env.step(zeros, zeros, zeros.astype(int))
    res = env.step(zeros, zeros, zeros.astype(int))
    assert res.episode_done.all() and res.truncated.all()
    assert res.episode_id.tolist() == [0, 1, 2] and env.episode_id.tolist() == [3, 4, 5]
    assert env.t.tolist() == [0, 0, 0] and res.obs.ego[..., 4].max() == 0.0
    fresh = BatchedNavEnv(cfg, 1, seed=1, auto_reset=False)
    fresh.reset(episode_ids=[4])
    np.testing.assert_array_equal(fresh.pos[0], env.pos[1])


def test_obstacles_move_exactly_as_rvo2():
    """Step pyrvo here with the episode's parameters and compare with what robots meet."""
    cfg = ScenarioConfig.from_dict({"scenario": "hybrid", "num_robots": 2, "num_obstacles": 4})
    env = BatchedNavEnv(cfg, 2, seed=3, auto_reset=False)
    env.reset()
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(60):
        env.step(*env.random_actions(rng))
        seen.append(env.world_state()["obstacle_pos"][:, :4])
        if not env.running.all():
            break
    orca = cfg.obstacle_orca
    for b in range(2):
        spec = env.specs[b]
        sim = pyrvo.RVOSimulator()
        sim.set_time_step(cfg.dt)
        for j in range(4):
            sim.add_agent(tuple(spec.obstacle_start[j]), spec.obstacle_neighbor_dist[j],
                          orca.max_neighbors, spec.obstacle_time_horizon[j],
                          spec.obstacle_time_horizon_obst[j], spec.obstacle_radius[j],
                          spec.obstacle_v_pref[j], (0.0, 0.0))
        for k in range(cfg.num_static_obstacles):
            sim.add_obstacle(static_polygon(spec.static_pos[k], spec.static_radius[k]))
        sim.process_obstacles()
        goal_idx = [0] * 4
        for t in range(len(seen)):
            for j in range(4):
                p = sim.get_agent_position(j)
                g = spec.obstacle_goals[j, goal_idx[j] % NUM_OBSTACLE_GOALS]
                if math.hypot(g[0] - p.x, g[1] - p.y) < orca.goal_tolerance:
                    goal_idx[j] += 1
                    g = spec.obstacle_goals[j, goal_idx[j] % NUM_OBSTACLE_GOALS]
                pref = obstacle_pref_velocity((p.x, p.y), tuple(g), spec.obstacle_v_pref[j], cfg.dt)
                sim.set_agent_pref_velocity(j, pref)
            sim.do_step()
            if t < env.t[b]:
                got = np.array([[sim.get_agent_position(j).x, sim.get_agent_position(j).y]
                                for j in range(4)])
                np.testing.assert_array_equal(seen[t][b], got)


def test_obstacle_rows_computed_in_pieces_are_one_rvo2_run():
    """The env steps RVO2 only as far as its episodes get (ObstacleStepper): the rows it
    computes piece by piece must be exactly the whole-episode run's, also across pieces."""
    cfg = ScenarioConfig.from_dict({"scenario": "hybrid", "num_robots": 3, "num_obstacles": 4,
                                    "collision_ends_episode": False, "max_steps": 120})
    spec = sample_episode(cfg, 5, 0)
    whole_pos, whole_vel = rollout_obstacles(cfg, spec)
    L, M = cfg.max_steps, 4
    pos, vel = np.zeros((L + 1, M, 2)), np.zeros((L + 1, M, 2))
    stepper = ObstacleStepper(cfg, spec)
    pos[0] = stepper.start
    for upto in (1, 2, 2, 35, 36, 90, 500):  # repeated, short, long and past the limit
        stepper.fill(pos, vel, upto)
        done = stepper.rows_done
        assert done == min(upto, L)
        np.testing.assert_array_equal(pos[: done + 1], whole_pos[: done + 1])
        np.testing.assert_array_equal(vel[: done + 1], whole_vel[: done + 1])
    env = BatchedNavEnv(cfg, 2, seed=5, auto_reset=False)
    env.reset()
    assert env.obstacle_rows_ready.tolist() == [0, 0]  # nothing stepped ahead at reset
    rng = np.random.default_rng(1)
    for _ in range(100):
        env.step(*env.random_actions(rng))
        assert (env.obstacle_rows_ready >= env.t).all()
        assert (env.obstacle_rows_ready <= np.minimum(env.t + OBSTACLE_ROWS_AHEAD, L)).all()
    assert env.t.tolist() == [100, 100]
    for b in range(2):
        ready = int(env.obstacle_rows_ready[b])
        np.testing.assert_array_equal(env.obstacle_traj[b, : ready + 1],
                                      rollout_obstacles(cfg, env.specs[b])[0][: ready + 1])


def test_training_option_collided_robot_done_episode_goes_on():
    env = hand_env(3, collision_ends_episode=False)
    r = env.config.robot_radius
    place(env, [[0.0, 0.0], [2 * r - 0.01, 0.0], [1.0, 1.0]],
          targets=[[-1, -1], [1, -1], [-1, 1]])
    res = env.step(np.zeros((1, 3)), np.zeros((1, 3)), np.array([[0, 1, 2]]))
    assert res.collided.tolist() == [[True, True, False]]
    assert res.robot_done.tolist() == [[True, True, False]] and not res.episode_done[0]
    before = env.pos[0, :2].copy()
    res = env.step(np.full((1, 3), 0.2), np.zeros((1, 3)), np.array([[0, 1, 2]]))
    np.testing.assert_array_equal(env.pos[0, :2], before)  # done robots hold still
    assert res.reward[0, :2].tolist() == [0.0, 0.0] and not res.robot_done.any()


def test_random_rollout_invariants():
    cfg = ScenarioConfig.from_dict({"num_robots": 4, "num_obstacles": 4})
    env = BatchedNavEnv(cfg, 8, seed=2, auto_reset=True)
    obs = env.reset()
    rng = np.random.default_rng(1)
    finished = 0
    for _ in range(60):
        res = env.step(*env.random_actions(rng))
        finished += int(res.episode_done.sum())
        assert res.reward.dtype == np.float32 and np.isfinite(res.reward).all()
        assert (np.linalg.norm(env.vel, axis=-1) <= cfg.v_pref + 1e-12).all()
        # each claimed target belongs to one robot, which claims exactly it
        for b, t in zip(*np.nonzero(res.claimed_by >= 0), strict=True):
            assert (res.claimed_by[b] == res.claimed_by[b, t]).sum() == 1
        obs = res.obs
    assert finished > 0 and obs.ego.shape == (8, 4, EGO_DIM)


EPISODE_FIELDS = ("robot_start", "robot_theta", "targets", "obstacle_start", "obstacle_goals",
                  "obstacle_radius", "obstacle_v_pref", "obstacle_neighbor_dist",
                  "obstacle_time_horizon", "obstacle_time_horizon_obst", "static_pos",
                  "static_radius")


def test_episodes_are_the_ones_every_result_was_measured_on():
    """Episode k of seed S must never change: every table in docs/results.md and every
    policy card was measured on these draws.  The digest is of sample_episode's output as it
    was before the draws were vectorised (2026-12-18, at e069d57), for every layout, rounded
    to 1e-6 (+ 0.0: no -0.0).  Not the raw float bytes: those differ between CPUs in the last
    bits (e069d57 itself hashed to d20b695c... on an AMD EPYC, 64feb847... on an Intel Xeon,
    whose draws agree to 0 difference with today's code on the same machine)."""
    import hashlib

    digest = hashlib.sha256()
    for name, n, m in [("square_crossing", 5, 5), ("circle_crossing", 4, 4),
                       ("scalability", 20, 10), ("hybrid", 5, 5), ("scalability", 12, 10)]:
        cfg = ScenarioConfig.builtin(name).replace(num_robots=n, num_obstacles=m)
        for seed in (0, 123, 777):
            for k in range(40):
                spec = sample_episode(cfg, seed, k)
                for field in EPISODE_FIELDS:
                    values = np.asarray(getattr(spec, field), dtype=np.float64)
                    digest.update(np.ascontiguousarray(np.round(values, 6) + 0.0).tobytes())
    assert digest.hexdigest() == (
        "90694f07330cd83cd91de696a934e60d7ab3fc7cde230592209c2767e42ef94e")
