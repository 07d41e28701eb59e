"""Scenario configuration: built-ins, strict loading, validation messages, CLI flags."""

from __future__ import annotations

import argparse

import pytest

from sim_node.config import ConfigError, ScenarioConfig, add_scenario_arguments, scenario_from_args


def test_builtins_follow_the_spec():
    sq = ScenarioConfig()
    assert (sq.arena_size, sq.dt, sq.max_steps, sq.robot_radius, sq.v_pref) == (
        3.0, 0.25, 320, 0.1, 0.2)
    assert sq.n_obstacles == sq.num_robots and sq.d_min == sq.robot_radius
    hy = ScenarioConfig.builtin("hybrid")
    assert hy.num_static_obstacles == 2 and hy.static_radius == pytest.approx(0.2)
    sc = ScenarioConfig.builtin("scalability")
    assert (sc.arena_size, sc.max_steps, sc.n_obstacles, sc.robot_radius) == (3.5, 400, 10, 0.05)
    assert sc.d_min == pytest.approx(sq.d_min) == pytest.approx(0.1)  # one d_min in every table
    assert ScenarioConfig.builtin("circle_crossing").layout == "circle"


@pytest.mark.parametrize(
    ("data", "name"),
    [
        ({"robot_radius": -0.1}, "robot_radius"),
        ({"num_targets": 4, "num_robots": 3}, "num_targets"),
        ({"num_robots": 60}, "num_robots"),
        ({"dt": 0}, "dt"),
        ({"kinematics": "diff"}, "kinematics"),
        ({"obstacle_radius": {"mean": 0.1, "std": -1}}, "obstacle_radius.std"),
        ({"reward": {"alphaa": 1}}, "reward.alphaa"),
        ({"robots": 3}, "robots"),
        ({"scenario": "nope"}, "scenario"),
        ({"max_steps": 2.5}, "max_steps"),
    ],
)
def test_invalid_configs_name_the_parameter(data, name):
    with pytest.raises(ConfigError, match=rf"^{name.replace('.', '[.]')}"):
        ScenarioConfig.from_dict(data)


def test_yaml_loading_is_strict(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("scenario: hybrid\nnum_robots: 4\nreward:\n  alpha: 0.3\n")
    cfg = ScenarioConfig.from_yaml(good)
    assert (cfg.scenario, cfg.num_robots, cfg.num_static_obstacles, cfg.reward.alpha) == (
        "hybrid", 4, 2, 0.3)
    bad = tmp_path / "bad.yaml"
    bad.write_text("num_robot: 4\n")
    with pytest.raises(ConfigError, match="num_robot: unknown parameter"):
        ScenarioConfig.from_yaml(bad)


def test_cli_flags_precedence(tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("num_robots: 4\ndetection_range: 0.8\n")
    parser = argparse.ArgumentParser()
    add_scenario_arguments(parser)
    args = parser.parse_args(["--scenario", "hybrid", "--scenario-file", str(params),
                              "--robots", "5",
                              "--set", "reward.alpha=0.1", "--set", "comm_range=2"])
    cfg = scenario_from_args(args)
    assert (cfg.scenario, cfg.num_robots, cfg.detection_range, cfg.comm_range) == (
        "hybrid", 5, 0.8, 2.0)
    assert cfg.reward.alpha == 0.1 and cfg.num_static_obstacles == 2
