"""Local observations on a hand-made scene: frames, nearest-first sort, padding, detection
range, comm mask, visibility of finished robots."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_node.observation import (
    EGO_DIM,
    OBST_DIM,
    ROBOT_DIM,
    TARGET_DIM,
    build_local_observation,
)


def scene(active=(True, True, True, True), arrived=(False, False, False, False), intent=None):
    # robot 0 at the origin facing +y; robot 3 at 0.3 m, robot 1 at 0.5 m, robot 2 at 1.2 m
    robots = np.array([[
        [0.0, 0.0, 0.0, 0.2, math.pi / 2, 0.1],
        [0.5, 0.0, 0.1, 0.0, 0.0, 0.1],
        [0.0, 1.2, 0.0, 0.0, 0.0, 0.1],
        [-0.3, 0.0, 0.0, 0.0, math.pi, 0.1],
    ]])
    obstacles = np.array([[
        [2.0, 0.0, 0.0, 0.0, 0.1],  # out of everyone's range but robot 1's (1.5 > 1.0: no)
        [0.0, 0.4, 0.1, 0.0, 0.12],
        [0.0, 0.2, 0.0, 0.0, 0.3],  # a padding row
    ]])
    present = np.array([[True, True, False]])
    targets = np.array([[[1.0, 0.0], [0.0, -1.0], [5.0, 5.0], [-1.0, 1.0]]])
    claimed = np.array([[False, True, False, False]])
    return build_local_observation(
        robots, np.array([arrived]), np.array([active]), obstacles, present, targets, claimed,
        v_pref=0.2, t_fraction=np.array([0.25]), detection_range=1.0, comm_range=1.5,
        robot_intent=None if intent is None else np.array([intent]),
    )


def test_shapes_dtypes_and_ego():
    o = scene()
    assert o.ego.shape == (1, 4, EGO_DIM) and o.robots.shape == (1, 4, 3, ROBOT_DIM)
    assert o.obstacles.shape == (1, 4, 3, OBST_DIM) and o.targets.shape == (1, 4, 4, TARGET_DIM)
    assert o.robots.dtype == np.float32 and o.robots_mask.dtype == bool
    assert o.comm_mask.shape == (1, 4, 4) and o.robot_ids.dtype == np.int64
    # world velocity (0, 0.2) of a robot facing +y is (0.2, 0) in its frame
    np.testing.assert_allclose(o.ego[0, 0], [0.2, 0.0, 0.1, 0.2, 0.25, 0.0, 0.0], atol=1e-7)


def test_last_turn_is_the_robots_own_heading_change_over_max_turn():
    """env.observe() carries each robot's last heading change / max_turn in the last ego
    column (0 on an episode's first step); a model without `last_turn` never reads it."""
    from sim_node import ScenarioConfig
    from sim_node.env import BatchedNavEnv

    env = BatchedNavEnv(ScenarioConfig.from_dict({"num_robots": 2, "num_obstacles": 0}), 1,
                        seed=0, auto_reset=False)
    first = env.reset(0)
    assert not first.ego[..., 6].any()
    m = env.config.max_turn
    obs = env.step(np.full((1, 2), 0.1), np.array([[m / 2, -2 * m]]), np.zeros((1, 2), int)).obs
    np.testing.assert_allclose(obs.ego[0, :, 6], [0.5, -1.0], atol=1e-6)  # clipped to max_turn


def test_robots_sorted_in_own_frame_with_padding():
    o = scene()
    # robot 0 sees robot 3 (0.3 m, world -x -> its +y... left) then robot 1 (0.5 m, right)
    assert o.robot_ids[0, 0].tolist() == [3, 1, -1]
    assert o.robots_mask[0, 0].tolist() == [True, True, False]
    np.testing.assert_allclose(o.robots[0, 0, 0, :7], [0.0, 0.3, 0.0, 0.0, 0.1, 0.3, 0.0],
                               atol=1e-7)
    assert not o.robots[0, 0, 0, 7:].any()  # no intents given: none announced
    # robot 1 moves with world (0.1, 0): in robot 0's frame (0, -0.1)
    np.testing.assert_allclose(o.robots[0, 0, 1, :7], [0.0, -0.5, 0.0, -0.1, 0.1, 0.5, 0.0],
                               atol=1e-7)
    assert not o.robots[0, 0, 2].any()  # padding is zero
    # robot 2 is 1.2 m away: outside detection range for robot 0, but a comm neighbour
    assert 2 not in o.robot_ids[0, 0]
    assert o.comm_mask[0, 0].tolist() == [False, True, True, True]
    assert not o.comm_mask[0].diagonal().any()
    # robot 1 (facing +x) sees robot 0 0.5 m behind it and robot 3 0.8 m behind
    assert o.robot_ids[0, 1].tolist() == [0, 3, -1]
    assert o.robots[0, 1, 0, 0] == pytest.approx(-0.5)


def test_obstacles_range_and_padding_rows():
    o = scene()
    assert o.obstacles_mask[0, 0].tolist() == [True, False, False]
    # obstacle at world (0, 0.4) is 0.4 m straight ahead; its velocity (0.1, 0) is to the right
    np.testing.assert_allclose(o.obstacles[0, 0, 0], [0.4, 0.0, 0.0, -0.1, 0.12, 0.4], atol=1e-6)
    assert not o.obstacles[0, 0, 1:].any()
    # the not-present row at (0, 0.2) never appears, for nobody
    # (robot 3 at (-0.3, 0) would see it at 0.36 m: it only sees obstacle 1, r = 0.12)
    assert o.obstacles_mask[0, 3].tolist() == [True, False, False]
    assert o.obstacles[0, 3, 0, 4] == pytest.approx(0.12)
    assert o.obstacles_mask[0, 2].tolist() == [True, False, False]  # robot 2: 0.8 m away


def test_targets_index_order_and_claimed_flag():
    o = scene()
    np.testing.assert_allclose(o.targets[0, 0, 0], [0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
                               atol=1e-6)
    assert o.targets[0, 0, :, 3].tolist() == [0.0, 1.0, 0.0, 0.0]
    assert o.targets_mask.all()


def test_finished_robots_visibility():
    # robot 3 arrived: still seen, flagged; robot 1 collided (neither active nor arrived): gone
    o = scene(active=(True, False, True, False), arrived=(False, False, False, True))
    assert o.robot_ids[0, 0].tolist() == [3, -1, -1]
    assert o.robots[0, 0, 0, 6] == 1.0
    assert not o.comm_mask[0, :, 1].any() and not o.comm_mask[0, 1].any()
    assert o.active[0].tolist() == [True, False, True, False]


def test_intents_on_robot_and_target_rows():
    # robot 1 (at (0.5, 0)) heads for target 0 at (1, 0); robot 3 (at (-0.3, 0)) for target 3
    # at (-1, 1); robot 2 (1.2 m away, not seen by robot 0) for target 0 as well
    o = scene(intent=[0, 0, 0, 3])
    row1 = o.robots[0, 0, 1]  # robot 0 sees robot 1 second (0.5 m); robot 0 faces +y
    # target 0 seen from robot 0: world (1, 0) -> its frame (0, -1); robot 1 is 0.5 m from it
    np.testing.assert_allclose(row1[7:], [0.0, -1.0, 0.5, 1.0], atol=1e-6)
    # target rows of robot 0: target 0 has rival robot 1 at 0.5 m (robot 2 is not seen);
    # target 3 has rival robot 3 at |(-1, 1) - (-0.3, 0)|
    t = o.targets[0, 0]
    assert t[0, 4:6].tolist() == pytest.approx([1.0, 0.5])
    assert t[3, 4:6].tolist() == pytest.approx([1.0, math.hypot(0.7, 1.0)])
    assert t[1, 4:6].tolist() == [0.0, 0.0] and t[2, 4:6].tolist() == [0.0, 0.0]
    # own_intent: each robot's own target row is flagged (robot 0 and 1: target 0; robot 3:
    # target 3), never by its own announcement as a rival
    assert o.targets[0, 0, :, 6].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert o.targets[0, 3, :, 6].tolist() == [0.0, 0.0, 0.0, 1.0]
    assert o.targets[0, 3, 3, 4] == 0.0  # robot 3 sees no other robot head for target 3
    # a robot that is not active (arrived, collided) announces nothing
    o = scene(active=(True, False, True, False), arrived=(False, False, False, True),
              intent=[0, 0, 0, 3])
    assert not o.targets[0, 0, :, 4].any()
    assert o.robots[0, 0, 0, 10] == 0.0  # robot 3, parked
    assert not o.targets[0, 3, :, 6].any()  # a parked robot heads for nothing
