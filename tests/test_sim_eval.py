"""ORCA evaluation, seeded episodes shared by batch sizes, the eval JSON, PettingZoo API."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from hrmr_nodes.cli import main
from sim_node import ScenarioConfig, make_parallel_env
from sim_node.evaluate import evaluate
from sim_node.orca_baseline import OrcaController, velocity_to_unicycle
from tests.test_ros_robustness import _descendants


def test_orca_evaluation_is_sane_and_batch_independent():
    cfg = ScenarioConfig.from_dict({"num_robots": 2})
    a = evaluate(OrcaController(), cfg, episodes=6, seed=0, batch_size=6)
    b = evaluate(OrcaController(), cfg, episodes=6, seed=0, batch_size=4)
    m = a.metrics
    assert m["success_rate"] + m["collision_rate"] + m["timeout_rate"] == pytest.approx(1.0)
    assert m["success_rate"] >= 0.5 and m["episodes"] == 6
    assert [r["episode_id"] for r in a.records] == list(range(6))
    for ra, rb in zip(a.records, b.records, strict=True):
        assert ra["outcome"] == rb["outcome"] and ra["steps"] == rb["steps"]
        assert ra["episode_reward"] == pytest.approx(rb["episode_reward"])


def test_close_passes_are_the_robots_gaps_after_each_step_hits_included():
    """`obstacle_pass_within` recomputed from the episodes' trajectories: each robot's closest
    surface gap to an obstacle over the frames after the steps it acted in."""
    from sim_node.evaluate import NEAR_MISS_GAPS

    cfg = ScenarioConfig.from_dict({"num_robots": 3, "num_obstacles": 3})
    result = evaluate(OrcaController(), cfg, episodes=40, seed=0, batch_size=16,
                      record_trajectories=40)
    low = [0] * len(NEAR_MISS_GAPS)  # the trajectories are rounded to 0.1 mm: a margin
    high = [0] * len(NEAR_MISS_GAPS)
    for record in result.records:
        traj = record["trajectory"]
        robots = np.array(traj["robot_pos"])  # (steps + 1, N, 2)
        obstacles = np.array(traj["obstacle_pos"])  # (steps + 1, M, 2)
        gap = (np.linalg.norm(robots[:, :, None] - obstacles[:, None], axis=-1)
               - np.array(traj["obstacle_radius"])[None, None]).min(axis=2) - traj["robot_radius"]
        for i, arrival in enumerate(traj["arrival_step"]):
            last = record["steps"] if arrival < 0 else arrival
            closest = gap[1:last + 1, i].min()
            low = [c + int(closest < g - 1e-3) for c, g in zip(low, NEAR_MISS_GAPS, strict=True)]
            high = [c + int(closest < g + 1e-3) for c, g in zip(high, NEAR_MISS_GAPS, strict=True)]
        if "obstacle" in record["collision_with"]:  # its robot's last gap is below 0
            assert gap[record["steps"]].min() < 0
    shares = result.metrics["obstacle_pass_within"]
    assert list(shares) == [f"{g:g} m" for g in NEAR_MISS_GAPS]
    counts = [round(v * 40 * 3) for v in shares.values()]
    assert all(a <= c <= b for a, c, b in zip(low, counts, high, strict=True)), (low, counts, high)
    assert high[0] - low[0] <= 2 and 0 < counts[0] < counts[1]
    hits = sum("obstacle" in r["collision_with"] for r in result.records)
    assert counts[0] >= hits > 0


def test_batches_in_processes_give_the_records_of_one_process():
    """`hrmr eval --workers`: the same batches, stepped by spawned processes each with its
    own copy of the checkpoint, give the same records (trajectories included)."""
    import functools

    import torch

    from hrmr_nodes.commands.eval import load_controller, worker_controller

    policy = "policies/checkpoints/hrmr-navi-r3.pt"
    cfg = ScenarioConfig.from_dict({"num_robots": 3, "num_obstacles": 3})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        alone = evaluate(load_controller(policy, True), cfg, episodes=7, seed=3, batch_size=3,
                         record_trajectories=4)
        spread = evaluate(load_controller(policy, True), cfg, episodes=7, seed=3,
                          batch_size=3, record_trajectories=4, workers=2,
                          make_controller=functools.partial(worker_controller, policy, True,
                                                            "optimal", 1))
    finally:
        torch.set_num_threads(threads)
    assert spread.metrics == alone.metrics
    assert [r["episode_id"] for r in spread.records] == list(range(7))
    assert json.dumps(spread.records) == json.dumps(alone.records)
    assert sum("trajectory" in r for r in spread.records) == 4
    with pytest.raises(ValueError, match="make_controller"):
        evaluate(OrcaController(), cfg, episodes=4, seed=0, batch_size=2, workers=2)


def test_velocity_to_unicycle_respects_the_bounds():
    speed, turn = velocity_to_unicycle(np.array([[[0.0, 0.2], [-0.1, 0.0]]]),
                                       np.array([[0.0, 0.0]]), np.pi / 3, 0.2)
    assert turn[0, 0] == pytest.approx(np.pi / 3) and abs(turn[0, 1]) == pytest.approx(np.pi / 3)
    assert speed[0, 0] == pytest.approx(0.2 * np.cos(np.pi / 6))
    assert speed[0, 1] == 0.0  # wanted heading is behind the turned heading


def test_hrmr_eval_writes_the_json_and_a_plot(tmp_path):
    out = tmp_path / "orca.json"
    rc = main(["eval", "--policy", "orca", "--robots", "2", "--obstacles", "2", "--episodes",
               "3", "--seed", "1", "--json", str(out), "--plot", str(tmp_path / "plots"),
               "--plot-episodes", "1", "--no-progress"])
    assert rc == 0
    data = json.loads(out.read_text())
    for key in ("success_rate", "collision_rate", "timeout_rate", "extra_time_mean",
                "extra_time_std", "mean_episode_reward", "episodes", "robots", "obstacles",
                "scenario", "seed"):
        assert key in data, key
    assert (data["episodes"], data["robots"], data["obstacles"], data["seed"]) == (3, 2, 2, 1)
    assert len(data["records"]) == 3
    assert (tmp_path / "plots" / "episode_0000.png").stat().st_size > 10_000


def test_hrmr_eval_bad_policy_is_a_clear_error(capsys):
    assert main(["eval", "--policy", "/nonexistent.pt", "--episodes", "1"]) == 2
    assert "no such checkpoint" in capsys.readouterr().err


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    env = make_parallel_env(num_robots=3, max_steps=40)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parallel_api_test(env, num_cycles=60)
    assert env.possible_agents == ["robot_0", "robot_1", "robot_2"]
    obs, _ = env.reset(seed=0)
    assert env.observation_space("robot_0").contains(obs["robot_0"])


@pytest.mark.parametrize("robots, obstacles",
                         [(n, m) for n in range(1, 6) for m in range(0, 6)])
def test_pettingzoo_parallel_api_any_counts(robots, obstacles):
    """One robot observes no other robot, a scenario may have no obstacle: both crashed
    (gymnasium's MultiBinary(0))."""
    from pettingzoo.test import parallel_api_test

    for flat in (False, True):
        env = make_parallel_env(num_robots=robots, num_obstacles=obstacles, max_steps=20,
                                flat=flat)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            parallel_api_test(env, num_cycles=10)
        env.reset(seed=1)
        assert env.state_space.contains(env.state())


def test_a_generic_learner_trains_on_the_flat_pettingzoo_env():
    """Issue 14: an RL library that knows only Box spaces and the ParallelEnv API (here a
    few lines of REINFORCE with a shared linear Gaussian policy, as CleanRL would write it)
    can train on the env: observations, actions, rewards and episode ends line up, and a
    step on the policy changes what it does."""
    import torch

    env = make_parallel_env(num_robots=3, max_steps=30, flat=True)
    agent = env.possible_agents[0]
    obs_dim = env.observation_space(agent).shape[0]
    space = env.action_space(agent)
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    policy = torch.nn.Linear(obs_dim, 3)
    log_std = torch.zeros(3, requires_grad=True)
    optimizer = torch.optim.Adam([*policy.parameters(), log_std], lr=1e-2)
    torch.manual_seed(0)
    before = policy.weight.detach().clone()
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        log_probs, rewards = [], []
        while env.agents:
            batch = torch.as_tensor(np.stack([obs[a] for a in env.agents]))
            dist = torch.distributions.Normal(policy(batch), log_std.exp())
            sample = dist.sample()
            log_probs.append(dist.log_prob(sample).sum(-1))
            action = low + (high - low) * torch.sigmoid(sample)
            obs, reward, terminated, truncated, _ = env.step(
                {a: action[i].numpy() for i, a in enumerate(env.agents)})
            rewards.append(torch.tensor([reward[a] for a in reward], dtype=torch.float32))
            assert set(terminated) == set(reward) == set(truncated)
        returns = torch.cat([r.sum().expand(len(r)) for r in rewards])
        loss = -(torch.cat(log_probs) * (returns - returns.mean())).mean()
        assert torch.isfinite(loss)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert not torch.equal(policy.weight, before)


def test_hrmr_plot_from_an_episode_record(tmp_path):
    assert main(["eval", "--policy", "orca", "--robots", "1", "--episodes", "1",
                 "--plot", str(tmp_path), "--plot-episodes", "1", "--no-progress"]) == 0
    out = tmp_path / "again.png"
    assert main(["plot", str(tmp_path / "episode_0000.json"), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000


def test_threads_zero_is_every_core_in_every_subcommand(monkeypatch):
    """`--threads 0` once meant every core for train, was refused by eval and was one thread
    for experiments: now one meaning, `hrmr_nodes.machine.torch_threads`."""
    import torch

    from hrmr_nodes.machine import torch_threads, usable_cores

    assert torch_threads(0) == usable_cores() and torch_threads(3) == 3
    before = torch.get_num_threads()
    try:
        assert main(["eval", "--policy", "orca", "--robots", "1", "--episodes", "1",
                     "--threads", "0", "--no-progress"]) == 0
        assert torch.get_num_threads() == usable_cores()
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("argv, message", [
    (["eval", "--policy", "orca", "--scenario-file", "missing.yaml"],
     "--scenario-file missing.yaml: cannot"),
    (["train", "--total-steps", "0"], "--total-steps must be >= 1"),
    (["train", "--total-steps", "10", "--curriculum", "[[0,1,0],"], "--curriculum: not JSON"),
    (["train", "--total-steps", "10", "--curriculum", "[[0,-1,0]]"], "--curriculum: expected"),
    (["launch", "--robots", "-3"], "--robots must be >= 1"),
    (["launch", "--obstacles", "-2"], "--obstacles must be >= 0"),
    (["launch", "--set", "max_steps"], "--set 'max_steps': expected KEY=VALUE"),
    (["train", "--threads", "-1"], "--threads must be >= 0"),
    (["eval", "--policy", "orca", "--threads", "-1"], "--threads must be >= 0"),
    (["experiments", "table3", "--threads", "-2"], "--threads must be >= 0"),
    (["bench", "train", "--threads", "-1"], "--threads must be >= 0"),
    (["train", "--total-steps", "10", "--update-chunk", "-5"], "--update-chunk must be >= 0"),
    (["train", "--total-steps", "10", "--teacher-weight", "nan"], "--teacher-weight must be"),
    (["train", "--total-steps", "10", "--teacher-horizon", "0"], "--teacher-horizon must be"),
    (["train", "--total-steps", "10", "--teacher-grid", "5x8"], "--teacher-grid: a grid needs"),
    (["train", "--total-steps", "10", "--teacher-mirror"], "teacher_mirror needs teacher_weig"),
    (["train", "--total-steps", "10", "--teacher-envs", "1"], "teacher_envs needs teacher_w"),
    (["train", "--total-steps", "10", "--teacher-components", "speed"],
     "teacher_components needs teacher_w"),
    (["train", "--total-steps", "10", "--gap-max-robots", "12"], "gap_max_robots needs gap_w"),
    (["train", "--total-steps", "10", "--gap-reduce", "max"], "gap_reduce needs gap_weight"),
    (["train", "--total-steps", "10", "--gap-decay", "linear"], "gap_decay needs gap_weight"),
    (["train", "--total-steps", "10", "--teacher-envs", "-1"], "teacher_envs must be >= 0"),
    (["train", "--total-steps", "10", "--teacher-weight", "1", "--teacher-margin", "-0.1"],
     "teacher_margin must be a number >= 0"),
    (["train", "--total-steps", "10", "--num-envs", "4", "--teacher-weight", "1",
      "--teacher-envs", "4"], "teacher_envs 4 leaves no sampled env"),
    (["eval", "--policy", "orca", "--safety-filter", "33"], "--safety-filter must be 0 (off)"),
    (["launch", "--safety-filter", "-1"], "--safety-filter must be 0 (off)"),
    (["eval", "--policy", "orca", "--filter-robots", "all"], "--filter-robots needs --safety"),
    (["eval", "--policy", "orca", "--filter-until", "arrival"], "--filter-until needs --safety"),
    (["launch", "--train", "--safety-filter", "8"], "--safety-filter is not for --train"),
])
def test_bad_flags_are_one_line_naming_the_flag(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.mark.parametrize("argv, new", [
    (["launch", "--params", "p.yaml"], "--ros-params"),
    (["run", "--results", "r.json"], "--json"),
    (["launch", "--quiet"], "--no-progress"),
    (["train", "--params", "s.yaml"], "--scenario-file"),
    (["eval", "--policy", "orca", "--params", "s.yaml"], "--scenario-file"),
])
def test_old_flag_names_say_the_new_one(argv, new, capsys):
    """Issue 14: one vocabulary; an old name is one line naming its successor, exit 2."""
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2
    assert f"{argv[-2] if argv[-1].endswith(('.yaml', '.json')) else argv[-1]} is now {new}" \
        in capsys.readouterr().err


def test_launch_counts_and_set_come_from_the_scenario_and_the_command_line(tmp_path):
    """`launch --scenario scalability` ran 5 robots while eval ran 12, and a scenario file's
    `num_robots` was ignored: counts left out are the scenario's, and `--set` applies last."""
    from hrmr_nodes.cli import build_parser
    from hrmr_nodes.commands.launch import config_from_args

    def ran(*argv):
        args = build_parser().parse_args(["launch", "--policy", "p.pt", *argv])
        return config_from_args(args).resolved_scenario()

    assert ran("--scenario", "scalability").num_robots == 12
    assert ran().num_robots == 3  # square_crossing's own
    (tmp_path / "two.yaml").write_text("num_robots: 2\nmax_steps: 90\n")
    from_file = ran("--scenario-file", str(tmp_path / "two.yaml"))
    assert (from_file.num_robots, from_file.max_steps) == (2, 90)
    both = ran("--scenario-file", str(tmp_path / "two.yaml"), "--robots", "4",
               "--set", "max_steps=70", "--set", "reward.alpha=0.3")
    assert (both.num_robots, both.max_steps, both.reward.alpha) == (4, 70, 0.3)
    run_args = build_parser().parse_args(["run"])
    assert run_args.robots == 5  # `make run`'s job stays 5 robots


def test_hrmr_plot_of_one_episode_keeps_the_default_picture(tmp_path):
    assert main(["eval", "--policy", "orca", "--robots", "1", "--episodes", "2",
                 "--plot", str(tmp_path / "p"), "--plot-episodes", "2", "--no-progress"]) == 0
    both = [json.loads((tmp_path / "p" / f"episode_000{k}.json").read_text()) for k in (0, 1)]
    (tmp_path / "e.json").write_text(json.dumps({"records": both}))
    assert main(["plot", str(tmp_path / "e.json"), "--episode", "1"]) == 0
    assert (tmp_path / "e_episode1.png").is_file() and not (tmp_path / "e.png").exists()


@pytest.mark.parametrize("command, shown", [
    (["train"], ["--lr LR               (default: 0.001)", "--seed SEED           (default: 0)",
                 "(default: the scenario's)", "(default 2,000,000; with --resume"]),
    (["eval"], ["(default: 100)", "(default: the scenario's)"]),
    (["bench", "train"], ["(default: 5/5 12/10 20/10"]),
])
def test_every_help_shows_the_defaults(command, shown, capsys):
    """Issue 14: `--help` of each subcommand states what a flag left out means."""
    with pytest.raises(SystemExit) as done:
        main([*command, "--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # the wrapping is the terminal's
    for expected in shown:
        assert " ".join(expected.split()) in text, expected


def _readme_commands() -> list[str]:
    """Every `hrmr ...` command of the README's bash blocks (continuations joined, comments
    and `...` placeholders dropped, `a && b` split)."""
    import re
    from pathlib import Path

    text = (Path(__file__).parents[1] / "README.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            for part in line.split("#")[0].split("&&"):
                part = part.replace("...", " ").strip()
                if part.startswith("hrmr "):
                    commands.append(part)
    return commands


def test_every_readme_example_parses(capsys):
    """Issue 14: the README's examples use today's flags (a renamed flag, say `--params`,
    would make argparse exit 2 here)."""
    import shlex

    from hrmr_nodes.cli import build_parser

    commands = _readme_commands()
    assert len(commands) >= 20
    parser = build_parser()
    for command in commands:
        try:
            parser.parse_args(shlex.split(command)[1:])
        except SystemExit as done:
            pytest.fail(f"README example does not parse ({done.code}): {command}\n"
                        f"{capsys.readouterr().err}")


def test_extra_time_tool_agrees_with_the_evaluation(monkeypatch):
    """tools/extra_time.py rebuilds each robot's extra time from positions and claims; its
    mean over the successful episodes must be `hrmr eval`'s extra_time_mean for the same
    episodes, and its two parts must add up to it."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "tools"))
    from extra_time import split_extra_time

    cfg = ScenarioConfig.builtin("square_crossing").replace(num_robots=3, num_obstacles=3)
    split = split_extra_time(OrcaController(cfg.robot_orca), cfg, 12, 777)
    ok = split["ok"]
    assert ok.sum() >= 6
    reference = evaluate(OrcaController(cfg.robot_orca), cfg, 12, 777).metrics
    assert split["extra"][ok].mean() == pytest.approx(reference["extra_time_mean"], abs=1e-9)
    np.testing.assert_allclose(split["slow"] + split["detour"], split["extra"], atol=1e-9)
    assert (split["path"][ok] > 0).all() and (split["switches"][ok] == 0).all()
    # the team lines: the last arrival is each episode's latest, and no claim is nearer
    # than the nearest target
    from extra_time import team_lines

    arrivals = split["arrival"][ok]
    lines = team_lines(split)
    assert f"last arrival {arrivals.max(axis=1).mean():.2f} s mean" in lines[2]
    assert lines[2].endswith(f"{np.sort(arrivals, axis=1).mean(axis=0)[-1]:.1f} s")
    last_extra = np.mean([split["extra"][e, np.flatnonzero(a == a.max())[-1]]
                          for e, a in zip(np.flatnonzero(ok), arrivals, strict=True)])
    assert lines[4].startswith(f"  the last robot of each episode: extra time {last_extra:.2f} s")
    assert lines[0].startswith("  target switches: 0, of them 0")  # ORCA's never switch here
    assert (split["left_lost_nearer"] <= split["left_lost"]).all()
    assert (split["left_lost"] <= split["switches"]).all()
    assert (split["straight"] >= split["nearest"] - 1e-9).all()


def test_lost_races_on_a_hand_made_episode(monkeypatch):
    """Robot 0 heads for target 0, then switches to target 1 while robot 1, nearer, takes
    target 0; robot 1 switches once too, but away from a target nobody claimed."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "tools"))
    from extra_time import lost_races

    targets = np.array([[[0.0, 0.0], [2.0, 0.0], [5.0, 5.0]]])
    sel = np.array([[[0, 2]], [[1, 0]], [[1, 0]]])  # (steps, B = 1, N = 2)
    pos = np.array([[[[1.0, 0.0], [0.5, 0.0]]]] * 3)  # robot 1 nearer target 0 throughout
    switched = (sel[1:] != sel[:-1]) & (sel[1:] >= 0) & (sel[:-1] >= 0)
    races = lost_races(sel, switched, pos, targets, claimed_by=np.array([[1, 0, -1]]))
    assert races["left_lost"].tolist() == [[1, 0]]
    assert races["left_lost_nearer"].tolist() == [[1, 0]]
    far = lost_races(sel, switched, pos[:, :, ::-1], targets,
                     claimed_by=np.array([[1, 0, -1]]))
    assert far["left_lost_nearer"].tolist() == [[0, 0]]  # now robot 0 was the nearer one
    assert races["lost_seen"].tolist() == [[0, 0]]  # robot 1 announced nothing at step 0

    # robot 0 sets out for target 0 at decision 1, after robot 1, 0.5 m away and nearer,
    # had announced it at decision 0
    sel = np.array([[[2, 0]], [[0, 0]], [[0, 0]], [[1, 0]]])
    pos = np.array([[[[1.0, 0.0], [0.5, 0.0]]]] * 4)
    switched = (sel[1:] != sel[:-1]) & (sel[1:] >= 0) & (sel[:-1] >= 0)
    claims = np.array([[1, 0, -1]])
    for ranges, seen, heard in (((1.0, 1.5), 1, 0), ((0.3, 1.0), 0, 1), ((0.2, 0.4), 0, 0)):
        races = lost_races(sel, switched, pos, targets, claims, ranges)
        assert races["left_lost"].tolist() == [[1, 0]]
        assert (races["lost_seen"][0, 0], races["lost_heard"][0, 0]) == (seen, heard)
    assert lost_races(sel, switched, pos[:, :, ::-1], targets, claims)["lost_seen"][0, 0] == 0


def test_oracle_ceiling_bounds_what_a_real_controller_achieves(monkeypatch):
    """tools/oracle_ceiling.py is an upper bound only if its relaxations are: every robot of an
    episode ORCA wins must be able to reach some target alive no later than ORCA's robot did,
    and an obstacle parked on the only target must make the episode unwinnable."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "tools"))
    from oracle_ceiling import SpaceTimeGrid, earliest_arrivals, winnable

    from sim_node.episodes import rollout_obstacles, sample_episode

    cfg = ScenarioConfig.builtin("square_crossing").replace(num_robots=2, num_obstacles=2)
    grid = SpaceTimeGrid(cfg, 0.02)
    records = evaluate(OrcaController(cfg.robot_orca), cfg, 6, 777).records
    won = [r for r in records if r["outcome"] == "success"]
    assert len(won) >= 3
    for rec in won:
        spec = sample_episode(cfg, 777, rec["episode_id"])
        arrive = earliest_arrivals(grid, cfg, spec, rollout_obstacles(cfg, spec)[0])
        assert winnable(arrive)
        steps = np.array(rec["arrival_time"]) / cfg.dt
        assert (arrive.min(axis=1) <= steps + 1e-6).all()

    one = cfg.replace(num_robots=1, num_obstacles=1)
    spec = sample_episode(one, 777, 0)
    parked = np.broadcast_to(spec.targets[0], (one.max_steps + 1, 1, 2))
    assert not winnable(earliest_arrivals(SpaceTimeGrid(one, 0.02), one, spec, parked))
    far = np.full((one.max_steps + 1, 1, 2), 10.0)
    free_run = earliest_arrivals(SpaceTimeGrid(one, 0.02), one, spec, far)
    straight = (np.linalg.norm(spec.targets[0] - spec.robot_start[0]) - one.d_min) / (
        one.v_pref * one.dt)
    assert winnable(free_run) and straight / 2 <= free_run[0, 0] <= straight + 1


def test_policy_whatif_rivals_and_contested_mask(monkeypatch):
    """tools/policy_whatif.py: rivals from within the detection range are the observation's
    own; a wider range only adds rivals; with contested targets masked no robot sets out for
    a target a nearer seen robot had announced (scal-v6 does, unmasked)."""
    from pathlib import Path

    import torch

    torch.set_num_threads(1)  # as the tool; two threads beside a busy core run 20x slower
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "tools"))
    import policy_whatif
    from extra_time import split_extra_time

    import policies.model as model_module
    from policies.controller import load_controller
    from sim_node.observation import build_local_observation

    rng = np.random.default_rng(5)
    B, N, T = 3, 6, 6
    states = np.concatenate([rng.uniform(0, 2, (B, N, 2)), rng.normal(0, 0.1, (B, N, 2)),
                             rng.uniform(-3, 3, (B, N, 1)), np.full((B, N, 1), 0.05)], -1)
    args = (states, np.zeros((B, N), bool), np.ones((B, N), bool), rng.uniform(0, 2, (B, 2, 5)),
            np.ones((B, 2), bool), rng.uniform(0, 2, (B, T, 2)), np.zeros((B, T), bool), 0.2,
            np.zeros(B), 1.0, 1.5, rng.integers(-1, T, (B, N)))
    plain = build_local_observation(*args)
    same = policy_whatif.widen_rivals(1.0)(*args)
    np.testing.assert_array_equal(same.targets, plain.targets)
    wide = policy_whatif.widen_rivals(3.0)(*args)
    assert (wide.targets[..., 4] >= plain.targets[..., 4]).all()
    assert wide.targets[..., 4].sum() > plain.targets[..., 4].sum()
    np.testing.assert_array_equal(wide.robots, plain.robots)

    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=8)
    controller = load_controller(
        Path(__file__).resolve().parents[1] / "policies/checkpoints/hrmr-navi-scal-v6.pt")
    free = split_extra_time(controller, cfg, 6, 777)
    monkeypatch.setattr(model_module, "_with_targets",
                        policy_whatif.mask_contested(model_module._with_targets))
    masked = split_extra_time(controller, cfg, 6, 777)
    assert free["lost_seen"].sum() > 0
    assert masked["lost_seen"].sum() == 0


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_eval_workers_end_with_a_killed_parent():
    """A killed `hrmr eval --workers 2` leaves no process stepping episodes on its own."""
    parent = subprocess.Popen(
        [sys.executable, "-m", "hrmr_nodes.cli", "eval", "--policy", "orca", "--robots", "12",
         "--scenario", "scalability", "--episodes", "4000", "--batch-size", "200",
         "--workers", "2", "--no-progress"], stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while len(workers := _descendants(parent.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(workers) >= 2, "the workers never started"
        time.sleep(2)  # the workers are stepping their first batches
    finally:
        parent.kill()
        parent.wait(timeout=30)
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers), "a worker outlived its parent"


class _Swing:
    """Slow driving with a fixed heading change, its sign flipped every `period` steps."""

    def __init__(self, degrees: float, period: int):
        self.turn, self.period = np.radians(degrees), period

    def reset(self, env):
        pass

    def act(self, env, obs):
        sign = np.where((env.t // self.period) % 2 == 0, 1.0, -1.0)[:, None]
        speed = np.full(env.pos.shape[:2], 0.05)
        return speed, np.broadcast_to(sign * self.turn, speed.shape).copy(), np.tile(
            np.arange(env.num_robots), (env.num_envs, 1))


@pytest.mark.parametrize("degrees, period, expected", [
    (40.0, 1, 1.0),  # every step after the first swings back
    (40.0, 2, 0.5),  # every second step does
    (20.0, 1, 0.0),  # swinging, but below the 25 degree threshold
    (40.0, 10**6, 0.0),  # always the same way round
])
def test_zigzag_share_counts_heading_changes_that_swing_back(degrees, period, expected):
    cfg = ScenarioConfig.from_dict({"num_robots": 2, "num_obstacles": 0, "max_steps": 41})
    m = evaluate(_Swing(degrees, period), cfg, episodes=3, seed=0).metrics
    assert m["zigzag_share"] == pytest.approx(expected, abs=0.03)
