"""Distributed training over real ROS 2 (Fast DDS): robots publish Transitions, the trainer node
updates with the shared MEPPO code and publishes PolicyUpdates that the robots verify and load.
"""

from __future__ import annotations

import hashlib
import re
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.config import MEPPOConfig, ModelConfig, RunConfig
from policies.trainer import Trainer
from sim_node.config import ScenarioConfig

pytestmark = pytest.mark.slow


@pytest.fixture
def tiny_policy(tmp_path: Path) -> Path:
    torch.set_num_threads(1)
    scenario = ScenarioConfig.builtin("square_crossing").replace(
        num_robots=2, num_targets=None, num_obstacles=0)
    path = tmp_path / "init.pt"
    Trainer(scenario, ModelConfig(hidden=32, intents=True, own_intent=True), MEPPOConfig(),
            RunConfig(num_envs=1, steps_per_update=8)).save(path)
    return path


@pytest.fixture
def short_episodes(tmp_path: Path) -> Path:
    path = tmp_path / "short.yaml"
    path.write_text("max_steps: 30\n")
    return path


def test_distributed_training_processes(ros_domain, tiny_policy, short_episodes, tmp_path):
    """1 simulator, 2 robot processes, trainer process: updates happen, robots switch to the
    new version (their transitions carry it), and received = used + dropped + pending."""
    from hrmr_nodes.launcher import LaunchConfig, launch
    from hrmr_nodes.trainer_node import version_path
    from policies.controller import load_model

    out = tmp_path / "ros_train.pt"
    # The update runs beside the robots (update_in_thread), so whether they switch within the
    # run depends on how fast the episodes go: 2 episodes passed in 0.7 s on a loaded machine,
    # before the first 0.36 s update reached them.  6 episodes leave several updates' margin.
    episodes = 6
    cfg = LaunchConfig(policy=tiny_policy, robots=2, obstacles=0, static_obstacles=0,
                       scenario_file=short_episodes, episodes=episodes, train=True,
                       steps_per_update=16, train_output=out, domain_id=ros_domain,
                       quiet=True, timeout_s=90)
    result = launch(cfg)
    assert result.exit_code == 0, (result.failures, result.node_reports)
    assert len(result.records) == episodes
    line = next(r for r in result.node_reports if r.startswith("trainer:"))
    updates = int(re.search(r"trainer: (\d+) updates", line).group(1))
    assert updates >= 1, line
    steps_used = int(re.search(r"updates, version \d+, (\d+) steps", line).group(1))
    assert steps_used == 16 * updates, line  # each update exactly steps_per_update steps
    # paced (the default): the simulator stopped after its share, 16 + 2 steps, for a version
    sim_line = next(r for r in result.node_reports if r.startswith("simulator"))
    assert cfg.steps_per_version() == 18 and "x for the trainer's next version" in sim_line, (
        sim_line)
    assert "(adds up)" in line, line
    received = int(re.search(r"received (\d+)", line).group(1))
    used = int(re.search(r"used (\d+)", line).group(1))
    dropped = int(re.search(r"dropped (\d+)", line).group(1))
    pending = int(re.search(r"pending (\d+)", line).group(1))
    assert received == used + dropped + pending and used > 0
    # every transition the robots published was received (how many depends on when each
    # robot's episode ended, which the updates change): at least a terminal one per episode
    published = [int(re.search(r"(\d+) transitions published", r).group(1))
                 for r in result.node_reports if r.startswith("robot_")]
    assert len(published) == 2 and all(n >= episodes for n in published), result.node_reports
    assert received == sum(published), (published, line)
    by_version = eval(re.search(r"by policy version (\{[^}]*\})", line).group(1))
    assert any(v >= 1 and n > 0 for v, n in by_version.items()), line  # robots switched
    model, data = load_model(out)  # weights_only, the same format as `hrmr train`
    assert data["counters"]["update"] == updates and model.config.hidden == 32
    announced = version_path(out, updates)
    assert hashlib.sha256(announced.read_bytes()).hexdigest() == hashlib.sha256(
        out.read_bytes()).hexdigest()


def _training_team(context, policy: Path, scenario_file: Path, extra=()):
    """A simulator and two training robots in this process (`extra`: parameters of all)."""
    from rclpy.parameter import Parameter

    from hrmr_nodes.robot_node import RobotNode
    from policies.controller import load_model
    from sim_node.ros_node import SimulatorNode

    sim = SimulatorNode([Parameter("robots", value=2), Parameter("obstacles", value=0),
                         Parameter("static_obstacles", value=0),
                         Parameter("scenario_file", value=str(scenario_file)),
                         Parameter("train", value=True), *extra], context=context)
    robots = [RobotNode(robot_id=i, model=load_model(policy)[0], context=context,
                        parameter_overrides=[Parameter("train", value=True),
                                             Parameter("comm_range", value=1.5), *extra])
              for i in range(2)]
    return sim, robots


def _run_publishing(context, nodes, sim, pub, updates: list) -> object:
    """Spin `nodes` until the episode ends (45 s at most), publishing each (step, message) of
    `updates` (emptied as it goes) once the simulator reaches that step; the executor."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    deadline = time.monotonic() + 45
    while not sim.finished and time.monotonic() < deadline:
        if updates and sim.stats.steps >= updates[0][0]:
            pub.publish(updates.pop(0)[1])
        executor.spin_once(timeout_sec=0.02)
    return executor


def test_bad_policy_updates_rejected_good_one_loaded(ros_domain, tiny_policy, short_episodes,
                                                     tmp_path):
    """A wrong-sha256 update and a corrupt checkpoint are rejected (robots keep acting with
    their policy); a good inline one goes live; rewards in the transitions add up to the
    episode's return."""
    import rclpy
    from hrmr_msgs.msg import EpisodeResult, PolicyUpdate, Transition

    from hrmr_msgs_py import topics
    from hrmr_msgs_py.convert import from_msg, to_msg
    from hrmr_msgs_py.qos import CONTROL_QOS, EXPERIENCE_QOS, POLICY_QOS

    torch.set_num_threads(1)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    nodes = []
    try:
        sim, robots = _training_team(context, tiny_policy, short_episodes)
        probe = rclpy.create_node("probe", context=context)
        nodes = [sim, *robots, probe]
        transitions: list[dict] = []
        results: list[dict] = []
        for i in range(2):
            probe.create_subscription(Transition, topics.robot_topic(i, topics.TRANSITION),
                                      lambda m: transitions.append(from_msg(m)), EXPERIENCE_QOS)
        probe.create_subscription(EpisodeResult, topics.group_topic(topics.EPISODE_RESULT),
                                  lambda m: results.append(from_msg(m)), CONTROL_QOS)
        pub = probe.create_publisher(PolicyUpdate, topics.POLICY_UPDATE, POLICY_QOS)
        good = tiny_policy.read_bytes()
        updates = [  # (at simulator step, message data)
            (0, {"version": 5, "sha256": "0" * 64, "uri": tiny_policy.as_uri(),
                 "checkpoint": np.zeros(0, np.uint8)}),
            (6, {"version": 6, "sha256": hashlib.sha256(b"not a checkpoint").hexdigest(),
                 "uri": "", "checkpoint": np.frombuffer(b"not a checkpoint", np.uint8)}),
            (12, {"version": 7, "sha256": hashlib.sha256(good).hexdigest(), "uri": "",
                  "checkpoint": np.frombuffer(good, np.uint8)}),
        ]
        executor = _run_publishing(context, nodes, sim, pub, [
            (step, to_msg(PolicyUpdate, data)) for step, data in updates])
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
        assert sim.finished, "the episode did not finish in time"
        steps = sim.stats.steps
        assert sim.stats.robots_held == 0  # the robots kept acting through the bad updates
        for robot in robots:
            assert robot.training.updates_rejected == 2
            assert robot.training.updates_loaded == 1 and robot.training.version == 7
            assert robot.stats.steps == steps
        versions = {t["policy_version"] for t in transitions}
        assert versions == {0, 7}, versions  # never 5 or 6
        acted = [t for t in transitions if not t["observation"]["terminal"]]
        assert len(acted) == 2 * steps and len(transitions) == 2 * (steps + 1)
        # the simulator's reward of step t reaches transition t: the sums are the returns
        assert len(results) == 1
        total = sum(t["reward"] for t in acted)
        assert total / 2 == pytest.approx(results[0]["mean_reward"], abs=1e-4)
        last = [t for t in acted if t["observation"]["step"] == steps - 1]
        assert all(t["done"] for t in last)
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=context)


def test_policy_updates_need_the_trainers_tag(ros_domain, tiny_policy, short_episodes,
                                              tmp_path):
    """Issue 13: with a keyring, an update is loaded only when the run's trainer tagged it
    and its model_config equals the robot's.  Refused: a correct-sha256 update with no key,
    one tagged by an insider holding robot_1's key, a trainer-tagged one of another
    architecture, and a replay of the genuine one."""
    import rclpy
    from hrmr_msgs.msg import PolicyUpdate
    from rclpy.parameter import Parameter

    from hrmr_msgs_py import topics
    from hrmr_msgs_py.auth import Keyring, Signer, create_keyring
    from hrmr_msgs_py.convert import to_msg
    from hrmr_msgs_py.qos import POLICY_QOS
    from hrmr_nodes.launcher import keyring_identities

    torch.set_num_threads(1)
    ring = create_keyring(tmp_path / "ring", keyring_identities(2))
    trainer, insider = (Signer(Keyring.load(ring, who)) for who in ("trainer", "robot_1"))
    other = tmp_path / "other.pt"
    scenario = ScenarioConfig.builtin("square_crossing").replace(
        num_robots=2, num_targets=None, num_obstacles=0)
    Trainer(scenario, ModelConfig(hidden=32, hops=1), MEPPOConfig(),
            RunConfig(num_envs=1, steps_per_update=8)).save(other)

    def update(version: int, path: Path) -> PolicyUpdate:
        blob = path.read_bytes()
        return to_msg(PolicyUpdate, {"version": version, "sha256": hashlib.sha256(
            blob).hexdigest(), "uri": "", "checkpoint": np.frombuffer(blob, np.uint8)})

    robot_ids = ["robot_0", "robot_1"]
    wrong_architecture = trainer.sign(update(7, other), robot_ids)
    genuine = trainer.sign(update(8, tiny_policy), robot_ids)
    updates = [  # (at simulator step, message)
        (0, update(5, tiny_policy)),
        (3, insider.sign(update(6, tiny_policy), robot_ids)),  # tags robot_0 only
        (6, wrong_architecture),
        (9, genuine),
        (15, genuine),
    ]
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    nodes = []
    try:
        sim, robots = _training_team(context, tiny_policy, short_episodes,
                                     [Parameter("keyring", value=str(ring))])
        probe = rclpy.create_node("rogue", context=context)
        nodes = [sim, *robots, probe]
        pub = probe.create_publisher(PolicyUpdate, topics.POLICY_UPDATE, POLICY_QOS)
        _run_publishing(context, nodes, sim, pub, updates)
        assert sim.finished and not updates, "the episode did not finish in time"
        assert sim.stats.robots_held == 0
        for robot in robots:
            assert robot.training.updates_rejected == 4, robot.training
            assert robot.training.updates_loaded == 1 and robot.training.version == 8
        for robot in robots:
            assert robot.auth.verifier.rejected == {"unsigned": 1, "sender not allowed here": 1,
                                                    "replayed": 1}
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=context)


def test_trainer_starts_from_a_shipped_policy_and_resumes_its_own_versions(tmp_path,
                                                                            ros_domain):
    """A weights-only checkpoint (what ships) starts a fresh optimiser instead of failing;
    a restarted trainer continues from its own output, so versions never go back."""
    import rclpy
    from rclpy.parameter import Parameter

    from hrmr_nodes.trainer_node import TrainerNode
    from policies.checkpoint import load_checkpoint, save_checkpoint

    shipped = tmp_path / "shipped.pt"
    full = load_checkpoint("policies/checkpoints/hrmr-navi-r3.pt")
    save_checkpoint(shipped, {k: v for k, v in full.items()
                              if k not in ("optimizer", "rng", "format", "version")})
    out = tmp_path / "out.pt"
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        params = [Parameter("policy", value=str(shipped)), Parameter("output", value=str(out))]
        node = TrainerNode(params, context=context)
        assert node.trainer.fresh_optimizer and node.version == full["counters"]["update"]
        node.trainer.update_index += 2  # two updates later ...
        node.trainer.save(out)
        node.destroy_node()
        again = TrainerNode(params, context=context)  # ... the trainer restarts
        assert again.version == full["counters"]["update"] + 2
        assert not again.trainer.fresh_optimizer
        again.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_an_update_does_not_stop_the_run(ros_domain, tiny_policy, short_episodes, tmp_path):
    """Issue 15: in one process the update runs in its own thread, so the simulator and the
    robots go on stepping meanwhile; what arrives during an update is used by the next one
    (policy lag 1, the PPO ratio corrects it), where max_version_lag 0 drops it as stale.
    The accounting adds up either way.  Unpaced: paced, the simulator waits for each update
    by design.  8 episodes: with 3, an update slowed by a busy machine (1.8 s, the CI's other
    test worker running the README chains) outlasted the rest of the run, and with lag 0 every
    transition after the first update was stale, so there was no second update."""
    from hrmr_nodes.launcher import LaunchConfig, launch

    figures = {}
    for lag in (0, 1):
        params = tmp_path / f"trainer{lag}.yaml"
        params.write_text(f"/trainer:\n  ros__parameters:\n    max_version_lag: {lag}\n")
        cfg = LaunchConfig(policy=tiny_policy, robots=2, obstacles=0, static_obstacles=0,
                           scenario_file=short_episodes, episodes=8, train=True,
                           steps_per_update=8, train_output=tmp_path / f"t{lag}.pt",
                           paced=False, domain_id=ros_domain, quiet=True, timeout_s=90,
                           single_process=True, params_file=params)
        result = launch(cfg)
        assert result.exit_code == 0, (result.failures, result.node_reports)
        line = next(r for r in result.node_reports if r.startswith("trainer:"))
        assert "(adds up)" in line, line
        assert int(re.search(r"trainer: (\d+) updates", line).group(1)) >= 2, line
        during = int(re.search(r"(\d+) received during updates", line).group(1))
        assert during > 0, line  # the run went on while the trainer updated
        by_lag = eval(re.search(r"used by policy lag (\{[^}]*\})", line).group(1))
        dropped = eval(re.search(r"dropped \d+ (\{[^}]*\})", line).group(1))
        received = int(re.search(r"received (\d+)", line).group(1))
        figures[lag] = (by_lag, dropped.get("stale version", 0) / received, line)
    # lag 0 uses only current transitions and drops stale ones; lag 1 uses transitions one
    # version behind, which lag 0 drops.  Not compared: the two runs' stale shares, which
    # depend on how long each run's updates take on a busy machine (CI: lag 1's share 0.77
    # against lag 0's 0.74 at 1.7 s per update)
    assert set(figures[0][0]) == {0} and figures[0][1] > 0, figures[0][2]
    assert set(figures[1][0]) <= {0, 1} and figures[1][0].get(1, 0) > 0, figures[1][2]


def test_groups_feed_one_trainer(ros_domain, tiny_policy, short_episodes, tmp_path):
    """Issue 15: two simulator groups (a simulator and two robot processes each, topics under
    /env_<k>) feed one trainer: each group runs its own episodes, scenes are keyed by group,
    and the accounting adds up for each group and in total."""
    from hrmr_nodes.launcher import LaunchConfig, launch

    cfg = LaunchConfig(policy=tiny_policy, robots=2, obstacles=0, static_obstacles=0,
                       scenario_file=short_episodes, episodes=2, train=True, groups=2,
                       steps_per_update=16, train_output=tmp_path / "g.pt",
                       domain_id=ros_domain, quiet=True, timeout_s=120)
    result = launch(cfg)
    assert result.exit_code == 0, (result.failures, result.node_reports)
    assert [r["episode_id"] for r in result.records] == [0, 1, 2, 3]
    # the two simulators share an identity but number their results apart: none looks replayed
    assert not any(r.startswith("launcher: results dropped") for r in result.node_reports)
    line = next(r for r in result.node_reports if r.startswith("trainer:"))
    assert "(adds up); by policy" in line, line
    groups = re.search(r"by group \[(.*)\]", line).group(1).split("; ")
    assert [g.split(":")[0] for g in groups] == ["env_0", "env_1"], line
    for text in groups:
        received, used = (int(re.search(rf"{w} (\d+)", text).group(1))
                          for w in ("received", "used"))
        assert text.endswith("(adds up)") and used > 0, text
        assert received >= 2 * 2 * 10, text  # both episodes of both robots reached it
    names = {r.split(":")[0] for r in result.node_reports}
    assert {"simulator@env_0", "simulator@env_1", "robot_1@env_1"} <= names, names


def test_robots_report_the_entropy_of_their_policys_recipe(tmp_path, ros_domain):
    """A policy trained with `--speed-entropy-weight 0` can be trained on over ROS: each robot
    reports the entropy of its Transition weighted as the checkpoint's recipe says (which
    the trainer node trains on with), read from the checkpoint (processes) or passed by the
    launcher (one process, where a robot gets a model without its checkpoint)."""
    import dataclasses
    import types

    import rclpy
    from rclpy.parameter import Parameter

    from hrmr_nodes.launcher import LaunchConfig
    from hrmr_nodes.robot_node import RobotNode
    from policies.controller import load_model

    scenario = ScenarioConfig.builtin("square_crossing").replace(
        num_robots=2, num_targets=None, num_obstacles=0)
    policy = tmp_path / "w0.pt"
    Trainer(scenario, ModelConfig(hidden=32), dataclasses.replace(
        MEPPOConfig(), speed_entropy_weight=0.0), RunConfig(num_envs=1, steps_per_update=8)
    ).save(policy)
    assert LaunchConfig(policy=policy, train=True).robot_parameters(0, 1.5)[
        "speed_entropy_weight"] == 0.0
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        from_file = RobotNode(robot_id=0, context=context, parameter_overrides=[
            Parameter("policy", value=str(policy)), Parameter("train", value=True)])
        given = RobotNode(robot_id=1, model=load_model(policy)[0], context=context,
                          parameter_overrides=[Parameter("train", value=True),
                                               Parameter("speed_entropy_weight", value=0.5)])
        assert (from_file.speed_entropy_weight, given.speed_entropy_weight) == (0.0, 0.5)
        out = types.SimpleNamespace(  # what `act` returns, with known entropies
            raw=torch.zeros(2), target=torch.tensor(0), log_prob=torch.tensor(-1.0),
            value=torch.tensor(0.0), entropy=torch.tensor(-1.5), speed_entropy=torch.tensor(-2.0))
        for robot, expected in ((from_file, -1.5 - (-2.0)), (given, -1.5 - 0.5 * (-2.0))):
            robot._key, robot._obs = (0, 0), {}
            robot._remember_action(out, torch.tensor(0.1), torch.tensor(0.0))
            assert robot._pending["entropy"] == pytest.approx(expected)
        for robot in (from_file, given):
            robot.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)



def test_trainer_rebuilds_the_own_intent_the_robots_saw():
    """The trainer rebuilds each robot's model input from its Transition: the own_intent
    column comes from the Transition's previous_target, the last_turn column from its
    previous_heading_change (through the real message), and the whole rebuilt observation
    equals the batched core's."""
    import numpy as np

    from hrmr_msgs_py.convert import from_msg, to_msg
    from hrmr_msgs_py.samples import message_class
    from hrmr_nodes.trainer_node import Scene, scene_tensors
    from sim_node.env import BatchedNavEnv
    from sim_node.ros_node import observation_data

    n = 3
    config = ScenarioConfig.builtin("square_crossing").replace(num_robots=n, num_obstacles=2)
    env = BatchedNavEnv(config, 1, seed=5, auto_reset=False)
    env.reset(episode_ids=np.array([0]))
    core = env.step(np.full((1, n), 0.1), np.array([[0.3, -0.2, 0.0]]),
                    np.array([[2, 0, 2]])).obs
    assert core.targets[0, :, :, 6].tolist() == [[0, 0, 1], [1, 0, 0], [0, 0, 1]]
    frame = {k: np.asarray(v)[0] if np.ndim(v) else v for k, v in env.world_state().items()}
    observations = observation_data(frame, config, episode=0, step=1, stamp_ns=0)
    scene = Scene()
    for i, obs in observations.items():
        msg = to_msg(message_class("Transition"), {
            "stamp_ns": 0, "robot_id": i, "policy_version": 0, "observation": obs,
            "raw_action": np.zeros(2, np.float32), "speed": 0.1, "heading_change": 0.0,
            "target_index": 0, "previous_target": int(env.intent[0, i]),
            "previous_heading_change": float(env.last_turn[0, i]), "log_prob": 0.0,
            "entropy": 0.0, "value": 0.0, "reward": 0.0, "done": False, "truncated": False})
        scene.transitions[i] = from_msg(msg)
    rebuilt = scene_tensors([scene], n, n - 1, 2, n)
    np.testing.assert_allclose(rebuilt.targets[0, 0].numpy(), core.targets[0], atol=1e-5)
    np.testing.assert_allclose(rebuilt.robots[0, 0].numpy(), core.robots[0], atol=1e-5)
    np.testing.assert_allclose(rebuilt.ego[0, 0].numpy(), core.ego[0], atol=1e-5)
    assert rebuilt.ego[0, 0, :, 6].abs().sum() > 0  # the last turns travelled


def test_paced_share_of_an_update_per_group(tmp_path):
    """Each group steps ceil(steps_per_update / K) + 2 per version; unpaced or not training,
    the simulators never wait."""
    from hrmr_nodes.launcher import LaunchConfig

    cfg = LaunchConfig(policy=tmp_path / "p.pt", train=True, steps_per_update=1024, groups=4)
    assert cfg.steps_per_version() == 258
    assert cfg.simulator_parameters(0)["steps_per_version"] == 258
    assert LaunchConfig(policy=tmp_path / "p.pt", train=True, steps_per_update=10,
                        groups=3).steps_per_version() == 6
    assert LaunchConfig(policy=tmp_path / "p.pt", train=True, paced=False).steps_per_version() == 0
    assert LaunchConfig(policy=tmp_path / "p.pt").steps_per_version() == 0
    assert LaunchConfig(policy=tmp_path / "p.pt", train=True,
                        mode="realtime").steps_per_version() == 0
