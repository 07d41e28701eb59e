"""The failure-analysis tools run on a shipped checkpoint and refuse what they cannot do."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).parents[1]
POLICY = "policies/checkpoints/hrmr-navi-v8.pt"


def _tool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "tools/obstacle_hits.py", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_obstacle_hits_prints_the_attention_on_obstacles():
    done = _tool(POLICY, "--robots", "3", "--episodes", "3", "--attention")
    assert done.returncode == 0, done.stderr
    assert "robot-obstacle hits in 3 episodes" in done.stdout
    rows = [line for line in done.stdout.splitlines() if "robot-steps (" in line]
    assert rows, done.stdout
    shares = 0.0
    for line in rows:  # a weight is in [0, 1]; the bands' shares add up to all the steps
        mean = float(line.split("mean ")[1].split(",")[0])
        assert 0.0 <= mean <= 1.0
        shares += float(line.split("(")[1].split("%")[0])
    assert abs(shares - 100.0) < 0.5


def test_before_the_hit_finds_the_turn_back_and_the_zigzags(monkeypatch):
    """A hand-made history: an obstacle that reverses two steps before the hit, with the robot
    0.15 m from it then, and a robot swinging 40 degrees each way for its last four turns."""
    import numpy as np

    monkeypatch.syspath_prepend(str(REPO / "tools"))
    from obstacle_hits import LOOK_BACK, _before_the_hit

    steps = LOOK_BACK + 1
    vel = np.zeros((steps, 1, 1, 2))
    vel[:, 0, 0, 0] = 0.2
    vel[-2:, 0, 0, 0] = -0.2  # the last two steps driven backwards
    turns = np.zeros((steps, 1, 1))
    turns[-5:, 0, 0] = np.radians([40, -40, 40, -40, 40])
    gaps = np.linspace(0.5, 0.0, steps).reshape(steps, 1, 1, 1)
    history = [(vel[t], turns[t], gaps[t]) for t in range(steps)]
    change, angle, gap, zigzags = _before_the_hit(history, 0, 0, 0)
    assert change == pytest.approx(0.4) and angle == pytest.approx(180.0)
    assert gap == pytest.approx(gaps[-3, 0, 0, 0])  # where it stood when it turned
    assert zigzags == 4
    vel[-2:, 0, 0, 0] = 0.2  # kept its course
    kept = _before_the_hit([(vel[t], turns[t], gaps[t]) for t in range(steps)], 0, 0, 0)
    assert kept[0] == pytest.approx(0.0)


def test_obstacle_hits_says_what_came_before_each_hit():
    """The tool prints the breakdown, one kind per hit."""
    import re

    done = _tool("orca", "--robots", "20", "--episodes", "10", "--scenario", "scalability")
    assert done.returncode == 0, done.stderr
    hits = int(re.search(r"(\d+) robot-obstacle hits", done.stdout).group(1))
    kinds = re.search(r"kept its course (\d+), turned back \(> 90 deg, a new goal\) (\d+), "
                      r"turned less (\d+)", done.stdout)
    assert hits > 0 and kinds, done.stdout
    assert sum(int(k) for k in kinds.groups()) == hits
    assert "zig-zag steps among its last 8 heading changes" in done.stdout


def test_obstacle_hits_behind_the_safety_filter_counts_the_hits_it_leaves():
    """The same seeded episodes with every command through the filter: ORCA at 20 robots
    hits 3 obstacles in 10 episodes alone, fewer behind the filter, and the tool says which
    it ran."""
    import re

    def hits(*extra: str) -> tuple[int, str]:
        done = _tool("orca", "--robots", "20", "--episodes", "10", "--scenario", "scalability",
                     *extra)
        assert done.returncode == 0, done.stderr
        return int(re.search(r"(\d+) robot-obstacle hits", done.stdout).group(1)), done.stdout

    alone, _ = hits()
    filtered, out = hits("--safety-filter", "8")
    assert "orca behind the safety filter (8 steps, robots none)" in out, out
    assert filtered < alone, (filtered, alone)
    done = _tool(POLICY, "--robots", "3", "--episodes", "1", "--attention", "--safety-filter", "8")
    assert done.returncode == 2 and "leave out --safety-filter" in done.stderr, done.stderr


def test_obstacle_hits_attention_needs_a_checkpoint():
    done = _tool("orca", "--robots", "3", "--episodes", "1", "--attention")
    assert done.returncode == 2 and "need a checkpoint" in done.stderr


def test_reactive_shield_compares_the_policy_with_and_without_the_filter():
    done = subprocess.run(
        [sys.executable, "tools/reactive_shield.py", "policies/checkpoints/hrmr-navi-scal-v7.pt",
         "--robots", "12", "--scenario", "scalability", "--episodes", "2", "--until", "both"],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = {line[:32].strip(): [float(x) for x in line[32:].split()]
            for line in done.stdout.splitlines()
            if line.startswith("policy") and "replaced" not in line}
    assert set(rows) == {"policy", "policy + filter", "policy + filter (until arrival)"}
    for success, timeout, *_ in rows.values():
        assert 0.0 <= success <= 1.0 and 0.0 <= timeout <= 1.0
    counts = {m[1]: (int(m[2]), int(m[3])) for m in re.finditer(
        r"^(.+): replaced (\d+) of (\d+) robot decisions", done.stdout, re.MULTILINE)}
    assert set(counts) == {"policy + filter", "policy + filter (until arrival)"}
    for replaced, decisions in counts.values():
        assert 0 < replaced < decisions
    bad = subprocess.run([sys.executable, "tools/reactive_shield.py", "orca", "--robots", "3",
                          "--horizon", "40"], cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "--horizon must be 1 to 32" in bad.stderr


def test_teacher_error_splits_the_teachers_distance_by_component():
    done = subprocess.run(
        [sys.executable, "tools/teacher_error.py", "policies/checkpoints/hrmr-navi-scal-v9.pt",
         "--robots", "12", "--scenario", "scalability", "--steps", "40", "--envs", "2",
         "--fit-steps", "5", "--grid", "9x25", "--held-out", "1"],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "grid 9x25" in done.stdout and "held out in the last 1" in done.stdout
    labelled, decisions = (int(w) for w in done.stdout.split("labels ")[1].split()[::2][:2])
    assert 0 < labelled < decisions
    rows = {line[:16].strip(): [float(x) for x in line[16:].split()]
            for line in done.stdout.splitlines() if line.startswith(("speed", "heading"))}
    assert set(rows) == {"speed", "heading change"}
    for column in (1, 3):  # each space's shares add up to one
        assert sum(r[column] for r in rows.values()) == pytest.approx(1.0, abs=0.011)
    for raw, _, command, _, edge in rows.values():
        assert raw >= 0.0 and 0.0 <= command <= 4.0 and 0.0 <= edge <= 1.0
    # the fit: a row of train and held-out distances before the first step and after the last
    fit_rows = [line.split() for line in done.stdout.split("held-out heading")[1].splitlines()
                if line.strip()]
    assert [int(row[0]) for row in fit_rows] == [0, 1, 2, 3, 4, 5]
    assert all(0.0 <= float(x) <= 4.0 for row in fit_rows for x in row[1:])
    for args, message in [(["orca", "--robots", "3"], "give a checkpoint"),
                          ([POLICY, "--robots", "3", "--envs", "1", "--fit-steps", "3"],
                           "--envs above it"),
                          ([POLICY, "--robots", "3", "--envs", "3", "--held-out", "3",
                            "--fit-steps", "3"], "--envs above it"),
                          ([POLICY, "--robots", "3", "--grid", "5x8"], "--grid: a grid needs"),
                          ([POLICY, "--robots", "3", "--lr", "nan"], "--lr must be a number > 0"),
                          ([POLICY, "--robots", "3", "--episodes", "5"],
                           "unrecognized arguments: --episodes")]:
        bad = subprocess.run([sys.executable, "tools/teacher_error.py", *args], cwd=REPO,
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and message in bad.stderr


def test_clearance_use_reads_the_columns_at_their_gain(tmp_path):
    """tools/clearance_use.py: weights with the columns zeroed move nothing, and the same policy
    stored at gain 10 (weights a tenth, rescaled as --init-from does) reads as the same policy."""
    from policies.checkpoint import load_checkpoint, regain_clearance_columns, save_checkpoint
    from policies.model import CLEARANCE_DIM

    source = "policies/training/hrmr-navi-scal-G38.pt"
    data = load_checkpoint(REPO / source)
    zero = {**data, "model": {k: v.clone() for k, v in data["model"].items()}}
    for head in ("actor", "critic"):
        zero["model"][f"{head}.0.weight"][:, -CLEARANCE_DIM:] = 0.0
    save_checkpoint(tmp_path / "zero.pt", zero)
    gain10 = {**data, "model_config": {**data["model_config"], "clearance_gain": 10.0},
              "model": regain_clearance_columns(data["model"], 1.0, 10.0)}
    save_checkpoint(tmp_path / "gain10.pt", gain10)
    done = subprocess.run(
        [sys.executable, "tools/clearance_use.py", source, str(tmp_path / "zero.pt"),
         str(tmp_path / "gain10.pt"), "--robots", "12", "--scenario", "scalability",
         "--steps", "30", "--envs", "2"],
        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = [[float(x) for x in line.split()[1:]] for line in done.stdout.splitlines()
            if line.startswith(("policies/", str(tmp_path)))]
    (g1, w1, e1, rest1, near1, *d1), (_, w0, _, _, _, *d0), (g10, w10, e10, _, near10, *d10) = rows
    assert (g1, g10) == (1.0, 10.0) and w1 > 0.0 and rest1 > 10 * w1
    assert w0 == 0.0 and d0 == [0.0, 0.0, 0.0]
    assert 0.0 < near1 < 1.0 and min(d1) > 0.0
    assert w10 == pytest.approx(w1 / 10, abs=1e-4) and e10 == pytest.approx(e1, abs=1e-4)
    assert near10 == near1 and d10 == pytest.approx(d1, abs=2e-4)
    for args, message in [([POLICY, "--robots", "3"], "trained without --clearance"),
                          ([source, "--robots", "3", "--within", "4"], "--within must be in")]:
        bad = subprocess.run([sys.executable, "tools/clearance_use.py", *args], cwd=REPO,
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and message in bad.stderr


def test_paired_outcomes_counts_the_episodes_one_policy_fixes_and_the_other_breaks(tmp_path):
    """Two real evaluations of the same episodes (ORCA with two target assignments), then the
    same file with two outcomes flipped by hand: the fixes and breaks are exactly those."""
    import json

    def evaluate(name: str, assignment: str) -> Path:
        out = tmp_path / name
        done = subprocess.run(
            [sys.executable, "-m", "hrmr_nodes.cli", "eval", "--policy", "orca",
             "--orca-assignment", assignment, "--robots", "4", "--episodes", "12", "--seed",
             "5", "--no-progress", "--json", str(out)],
            cwd=REPO, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        return out

    def tool(*paths: Path) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "tools/paired_outcomes.py", *map(str, paths)],
                              cwd=REPO, capture_output=True, text=True, timeout=60)

    reference = evaluate("optimal.json", "optimal")
    nearest = evaluate("nearest.json", "nearest")
    data = json.loads(reference.read_text())
    records = data["records"]
    won = next(r for r in records if r["outcome"] == "success")
    lost = next((r for r in records if r["outcome"] != "success"), None)
    won["outcome"] = "collision"
    if lost is not None:
        lost["outcome"] = "success"
    flipped = tmp_path / "flipped.json"
    flipped.write_text(json.dumps(data))
    done = tool(reference, nearest, flipped)
    assert done.returncode == 0, done.stderr
    row = next(line for line in done.stdout.splitlines() if line.startswith(str(flipped)))
    fixes = 0 if lost is None else 1
    assert row.split()[2:4] == [str(fixes), "1"]
    fails = {r["episode_id"] for r in json.loads(reference.read_text())["records"]
             if r["outcome"] != "success"}
    other = {r["episode_id"] for r in json.loads(nearest.read_text())["records"]
             if r["outcome"] != "success"}
    row = next(line for line in done.stdout.splitlines() if line.startswith(str(nearest)))
    assert row.split()[1:4] == [str(len(other)), str(len(fails - other)), str(len(other - fails))]
    data["seed"] = 6
    (tmp_path / "other_seed.json").write_text(json.dumps(data))
    refused = tool(reference, tmp_path / "other_seed.json")
    assert refused.returncode != 0 and "other episodes than" in refused.stderr
    assert "seed 6 (not 5)" in refused.stderr


class _FixedCommand:
    """A controller driving every robot with one command: the kinds `tools/timeouts.py`
    names must come out of the real env's own traces."""

    def __init__(self, speed: float, turn: float):
        self.speed, self.turn = speed, turn

    def reset(self, env) -> None:
        pass

    def act(self, env, obs):
        import numpy as np

        shape = env.pos.shape[:2]
        return (np.full(shape, self.speed), np.full(shape, self.turn),
                np.zeros(shape, dtype=np.int64))


@pytest.mark.parametrize("speed, turn, kind", [(0.0, 0.0, "stalled"), (1.0, 0.5, "circling")])
def test_timeouts_tells_a_circling_robot_from_a_stalled_one(monkeypatch, speed, turn, kind):
    """Robots that hold still, or turn on the spot's circle at v_pref, time the episode out
    and are all of that kind, with what they drove over the last steps."""
    monkeypatch.syspath_prepend(str(REPO / "tools"))
    from timeouts import kinds, record, timed_out_robots, trace_lines

    from sim_node.config import ScenarioConfig

    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=3, num_obstacles=0,
                                                         max_steps=60)
    trace = record(_FixedCommand(speed * cfg.v_pref, turn), cfg, episodes=4, seed=3)
    assert (trace.outcome == 3).all()
    rows = timed_out_robots(trace, last=40)
    assert len(rows["path"]) == 12
    assert kinds(rows)[kind].all()
    expected_path = 39 * speed * cfg.v_pref * cfg.dt
    assert rows["path"] == pytest.approx(np.full(12, expected_path), abs=1e-6)
    assert (rows["obstacle_gap_min"] == np.inf).all() and (rows["robot_gap_min"] > 0).all()
    if kind == "circling":  # the trace gives the command back: v_pref, 0.5 rad a step
        lines = trace_lines(trace, episode=0, every=20)
        assert lines[0].startswith("  episode 0, robot ") and len(lines) == 4
        assert all("speed 1.00 v_pref, turn +29 deg; 0 obstacles in view" in x
                   for x in lines[1:]), lines


def test_timeouts_prints_the_kinds_of_a_policys_timed_out_robots():
    done = subprocess.run([sys.executable, "tools/timeouts.py", POLICY, "--robots", "3",
                           "--episodes", "4", "--last", "1"], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 2 and "--last must be >= 2 steps" in done.stderr
    done = subprocess.run([sys.executable, "tools/timeouts.py", POLICY, "--robots", "3",
                           "--episodes", "4"], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "of 4 episodes timed out" in done.stdout
    assert "last robots driving alone, every episode" in done.stdout, done.stdout


def test_line_until_counts_the_labels_and_charges_both_ways():
    done = subprocess.run([sys.executable, "tools/line_until.py",
                           "policies/checkpoints/hrmr-navi-scal-v9.pt", "--robots", "6",
                           "--envs", "1", "--steps", "60"], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    found = {}
    for what in ("teacher labels", "gap-term charges"):
        line = next(x for x in done.stdout.splitlines() if x.strip().startswith(what))
        found[what] = (int(line.split(": ")[1].split(" over")[0]),
                       int(line.split("horizon, ")[1].split(" until")[0]))
    # a line ended early is checked over fewer steps: its smallest gap can only grow
    whole, until = found["gap-term charges"]
    assert 0 <= until <= whole and whole > 0, done.stdout


def test_timeouts_counts_the_steps_outside_the_arena_apart_for_the_last_robot(monkeypatch):
    """A hand-made trace of one 3.5 m arena: robot 0 drives alone at x = 2.1 m (0.35 m
    beyond the edge) once robot 1 has stopped; 2.0 m (0.25 m beyond) is not yet outside."""
    monkeypatch.syspath_prepend(str(REPO / "tools"))
    from timeouts import Trace, outside_shares

    pos = np.array([[[[2.0, 0.0], [0.0, 0.0]]], [[[2.1, 0.0], [0.0, 0.0]]],
                    [[[2.1, 0.0], [0.0, 0.0]]], [[[0.0, 1.0], [0.0, 0.0]]]])  # (4, 1, 2, 2)
    active = np.array([[[True, True]], [[True, True]], [[True, False]], [[True, False]]])
    trace = Trace(pos=pos, active=active, selected=np.zeros((4, 1, 2), int),
                  free=np.ones((4, 1, 1), bool), obstacle_gap=np.ones((4, 1, 2)),
                  robot_gap=np.ones((4, 1, 2)), obstacles_seen=np.zeros((4, 1, 2), int),
                  targets=np.zeros((1, 1, 2)),
                  outcome=np.array([3]), dt=0.25, v_pref=0.2, half_arena=1.75)
    alone, crowd = outside_shares(trace)
    assert alone == pytest.approx(0.5)  # steps 2 and 3 alone, outside at step 2
    assert crowd == pytest.approx(0.25)  # steps 0 and 1, two robots each: robot 0 at step 1


def test_timeouts_measures_how_straight_the_last_robot_heads_for_its_target(monkeypatch):
    """Robot 0 drives alone towards its target (at x = 1) for two steps with an obstacle far
    off, then sideways for two with one near (cosines 0, then slightly negative, the target
    now a little behind the side), and the episode is counted as timed out; an episode whose
    robots never drive alone is left out."""
    monkeypatch.syspath_prepend(str(REPO / "tools"))
    from timeouts import Trace, last_robot_heading

    xs = [[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.2, 0.1], [0.2, 0.2]]
    pos = np.zeros((5, 2, 2, 2))
    pos[:, 0, 0] = xs
    active = np.ones((5, 2, 2), bool)
    active[:, 0, 1] = False  # episode 0: robot 0 alone from the start; episode 1: never
    gap = np.ones((5, 2, 2))
    gap[2:, 0, 0] = 0.1
    trace = Trace(pos=pos, active=active, selected=np.zeros((5, 2, 2), int),
                  free=np.ones((5, 2, 1), bool), obstacle_gap=gap, robot_gap=np.ones((5, 2, 2)),
                  obstacles_seen=np.zeros((5, 2, 2), int),
                  targets=np.array([[[1.0, 0.0]], [[1.0, 0.0]]]), outcome=np.array([3, 1]),
                  dt=0.25, v_pref=0.4, half_arena=1.75)
    rows = last_robot_heading(trace)
    assert rows["steps"].tolist() == [5.0] and rows["timed_out"].tolist() == [1.0]
    assert rows["cos_clear"][0] == pytest.approx(1.0)
    away = -0.1 / math.hypot(0.8, 0.1)
    assert rows["cos_near"][0] == pytest.approx((0.0 + away) / 2)
    assert rows["cos"][0] == pytest.approx((2.0 + away) / 4)


def test_averaged_commands_of_one_policy_twice_are_that_policy(monkeypatch):
    """Two copies of one policy average to its own commands and vote its own targets, so the
    episodes end as the policy's alone do; a second, different policy changes them."""
    monkeypatch.syspath_prepend(str(REPO / "tools"))
    from averaged_commands import AveragedCommands

    from policies.controller import load_controller
    from sim_node.config import ScenarioConfig
    from sim_node.evaluate import evaluate

    cfg = ScenarioConfig.builtin("scalability").replace(num_robots=12)
    v9 = "policies/checkpoints/hrmr-navi-scal-v9.pt"

    def records(controller):
        return [(r["outcome"], r["steps"]) for r in
                evaluate(controller, cfg, 4, 777).records]

    alone = records(load_controller(v9))
    assert records(AveragedCommands([load_controller(v9), load_controller(v9)])) == alone
    other = AveragedCommands([load_controller(v9), load_controller(POLICY)])
    assert records(other) != alone
    done = subprocess.run([sys.executable, "tools/averaged_commands.py", v9, "--robots", "3"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "two or more policies" in done.stderr


def test_gap_charges_straight_command_drives_at_v_pref_towards_the_target(monkeypatch):
    """Targets ahead, beside and behind: the straight command is v_pref with the heading change
    towards the target, clipped at the step's limit (as near it as `from_env_action` aims)."""
    import torch

    monkeypatch.syspath_prepend(str(REPO / "tools"))
    from gap_charges import straight_command

    from policies.model import RAW_LIMIT, TorchObs, to_env_action
    from sim_node.observation import EGO_DIM, TARGET_DIM

    targets = torch.zeros(1, 3, 1, TARGET_DIM)
    targets[0, :, 0, :2] = torch.tensor([[1.0, 0.0], [0.5, 0.3], [-1.0, 0.01]])
    ego = torch.zeros(1, 3, EGO_DIM)
    ego[..., 3] = 0.2
    obs = TorchObs(ego=ego, robots=torch.zeros(1, 3, 0, 1),
                   robots_mask=torch.zeros(1, 3, 0, dtype=torch.bool),
                   obstacles=torch.zeros(1, 3, 0, 1),
                   obstacles_mask=torch.zeros(1, 3, 0, dtype=torch.bool), targets=targets,
                   targets_mask=torch.ones(1, 3, 1, dtype=torch.bool),
                   comm_mask=torch.zeros(1, 3, 3, dtype=torch.bool),
                   active=torch.ones(1, 3, dtype=torch.bool))
    max_turn = math.pi / 4
    raw = straight_command(obs, torch.zeros(1, 3, dtype=torch.long), max_turn, 1.2)
    speed, turn = to_env_action(raw, ego[..., 3], max_turn, 1.2)
    assert speed[0].tolist() == pytest.approx([0.2, 0.2, 0.2])
    assert turn[0].tolist() == pytest.approx([0.0, math.atan2(0.3, 0.5), RAW_LIMIT * max_turn])


def test_gap_charges_prints_the_three_groups_and_refuses_orca():
    done = subprocess.run([sys.executable, "tools/gap_charges.py",
                           "policies/checkpoints/hrmr-navi-scal-v9.pt", "--robots", "4",
                           "--episodes", "2"], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    crowd = next(x for x in lines if x.strip().startswith("crowd"))
    share = float(crowd.split("own command charged ")[1].split(",")[0])
    assert 0.0 <= share <= 1.0 and int(crowd.split()[1]) > 0, done.stdout
    assert any(x.strip().startswith("alone, timed out") for x in lines)
    refused = subprocess.run([sys.executable, "tools/gap_charges.py", "orca", "--robots", "3"],
                             cwd=REPO, capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "give a checkpoint, not orca" in refused.stderr
