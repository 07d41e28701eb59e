"""The ROS runtime computes exactly what the in-process core and policy compute.

Same seed, same checkpoint, deterministic actions: the robots' trajectories recorded from
real nodes over DDS (one process per node) equal the batched in-process rollout, and the
episode outcomes match.  This is what makes `hrmr eval` numbers valid for the ROS product.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from hrmr_nodes.bag_episodes import episodes_from_bag
from hrmr_nodes.launcher import LaunchConfig, launch
from policies.checkpoint import save_checkpoint
from policies.config import ModelConfig, to_dict
from policies.controller import load_controller
from policies.model import HRMRNavi
from sim_node.config import ScenarioConfig
from sim_node.env import BatchedNavEnv

pytestmark = pytest.mark.slow
SEED, EPISODES, ROBOTS = 3, 2, 3


def write_policy(path: Path, seed: int = 0, **model) -> Path:
    """A randomly initialised but real HRMR-Navi checkpoint (what `hrmr train` would load)."""
    torch.manual_seed(seed)
    config = ModelConfig(**model)
    save_checkpoint(path, {
        "model": HRMRNavi(config).state_dict(), "model_config": to_dict(config),
        "meppo_config": {}, "run_config": {}, "scenario": {}, "counters": {},
    })
    return path


def in_process_rollout(policy: Path, config: ScenarioConfig, episode: int, wrap=None):
    controller = load_controller(policy, deterministic=True)
    if wrap is not None:
        controller = wrap(controller)
    env = BatchedNavEnv(config, num_envs=1, seed=SEED, auto_reset=False)
    obs = env.reset(episode_ids=np.array([episode]))
    controller.reset(env)
    positions = [env.pos[0].copy()]
    while True:
        result = env.step(*controller.act(env, obs))
        obs = result.obs
        positions.append(env.pos[0].copy())
        if result.episode_done[0]:
            return np.stack(positions), result.records()[0]


@pytest.mark.parametrize("single_process,intents", [(False, True), (True, False)],
                         ids=["processes-intents", "one-process"])
def test_ros_rollout_equals_in_process(tmp_path: Path, ros_domain: int, single_process: bool,
                                       intents: bool):
    """Intents travel on the Observation's `robot_intents` and must reach the model as the
    core computes them, and a robot's own last target (`own_intent`, which the robot node
    remembers) as the core's env.intent, and its own last heading change (`last_turn`, also
    remembered by the robot node) as the core's env.last_turn; a model without them reads the
    older columns only.  The robot node squashes speed with the model's speed_headroom as the
    core does."""
    check_rollout(tmp_path, ros_domain, single_process, hidden=32, intents=intents,
                  own_intent=intents, last_turn=intents, speed_headroom=1.1 if intents else 1.0)


@pytest.mark.parametrize("model", [{"architecture": "lstm", "hops": 0}, {"architecture": "ta"}],
                         ids=["lstm", "ta"])
def test_baselines_run_on_the_same_nodes(tmp_path: Path, ros_domain: int, model: dict):
    """The learned baselines (docs/baselines.md) are the same nodes with another checkpoint."""
    check_rollout(tmp_path, ros_domain, True, hidden=32, **model)


def check_rollout(tmp_path: Path, ros_domain: int, single_process: bool, **model) -> None:
    policy = write_policy(tmp_path / "policy.pt", **model)
    bag = tmp_path / "run.mcap"
    result = launch(LaunchConfig(
        policy=policy, robots=ROBOTS, episodes=EPISODES, seed=SEED, record=bag,
        domain_id=ros_domain, single_process=single_process, quiet=True, timeout_s=240,
        # equality needs every message: deadlines far beyond any load-induced delay
        step_deadline=30.0, hop_deadline=10.0,
    ))
    assert result.exit_code == 0, result.failures
    recorded = {e["episode_id"]: e["trajectory"] for e in episodes_from_bag(bag)}
    config = ScenarioConfig.builtin("square_crossing").replace(num_robots=ROBOTS)
    assert sorted(recorded) == list(range(EPISODES))
    check_standard_topics(bag, [in_process_rollout(policy, config, r["episode_id"])[0]
                                for r in result.records])
    for record in result.records:
        k = record["episode_id"]
        expected_pos, expected = in_process_rollout(policy, config, k)
        got = np.asarray(recorded[k]["robot_pos"])
        steps = recorded[k]["steps"]  # world states are best effort: a sample may be lost
        assert len(steps) >= 0.9 * len(expected_pos) and steps[-1] == len(expected_pos) - 1
        np.testing.assert_allclose(got, expected_pos[steps], atol=1e-5, err_msg=f"episode {k}")
        assert record["outcome"] == expected["outcome"]
        assert record["steps"] == expected["steps"]
        assert record["episode_reward"] == pytest.approx(expected["episode_reward"], abs=1e-6)
    check_bag_decodes(model.get("hops", 2) > 0, bag, result.records)


@pytest.mark.parametrize("until", ["horizon", "arrival"])
def test_the_robot_nodes_safety_filter_equals_the_in_process_one(tmp_path: Path, ros_domain: int,
                                                                 until: str):
    """`hrmr launch --safety-filter 8 --filter-robots all [--filter-until arrival]`: each robot
    node filters its own command from its Observation (`filter_observed_command`); the
    trajectories equal the in-process rollout behind `SafetyFilteredController`, which reads
    the whole env."""
    from policies.safety_filter import SafetyFilteredController

    policy = write_policy(tmp_path / "policy.pt", hidden=32)
    bag = tmp_path / "run.mcap"
    result = launch(LaunchConfig(
        policy=policy, robots=ROBOTS, episodes=1, seed=SEED, record=bag, domain_id=ros_domain,
        single_process=True, quiet=True, timeout_s=240, step_deadline=30.0, hop_deadline=10.0,
        safety_filter=8, filter_robots="all", filter_until=until,
    ))
    assert result.exit_code == 0, result.failures
    config = ScenarioConfig.builtin("square_crossing").replace(num_robots=ROBOTS)
    shields = []

    def shielded(controller):
        shields.append(SafetyFilteredController(controller, 8, robots="all",
                                                until_arrival=until == "arrival"))
        return shields[-1]

    expected_pos, expected = in_process_rollout(policy, config, 0, wrap=shielded)
    assert shields[0].replaced > 0  # the episode exercises the filter
    recorded = next(iter(episodes_from_bag(bag)))["trajectory"]
    steps = recorded["steps"]
    assert len(steps) >= 0.9 * len(expected_pos) and steps[-1] == len(expected_pos) - 1
    np.testing.assert_allclose(np.asarray(recorded["robot_pos"]), expected_pos[steps], atol=1e-5)
    assert result.records[0]["outcome"] == expected["outcome"]
    replaced = sum(int(line.split(" commands replaced")[0].rsplit(", ", 1)[-1])
                   for line in result.node_reports if "replaced by the safety filter" in line)
    assert replaced == shields[0].replaced


def check_standard_topics(bag: Path, trajectories: list[np.ndarray]) -> None:
    """Each robot's nav_msgs/Odometry poses are positions of its in-process trajectory
    (best effort: a sample may be lost); obstacles come as a geometry_msgs/PoseArray."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    poses: dict[str, list] = {}
    with bag.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages(
                topics=[f"/robot_{i}/odom" for i in range(ROBOTS)] + ["/obstacles"]):
            poses.setdefault(channel.topic, []).append(msg)
    steps = sum(len(t) for t in trajectories)
    assert len(poses.get("/obstacles", [])) >= 0.9 * steps
    for i in range(ROBOTS):
        odom = poses[f"/robot_{i}/odom"]
        assert len(odom) >= 0.9 * steps and odom[0].header.frame_id == "world"
        expected = np.concatenate([t[:, i] for t in trajectories])
        got = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for m in odom])
        nearest = np.abs(got[:, None, :] - expected[None]).max(-1).min(1)
        # 1e-5 m: float32 sums in another order (one robot vs a batch) differ in the last bits
        assert nearest.max() < 1e-5, f"robot {i}: an odometry pose off its trajectory"


def check_bag_decodes(communicates: bool, bag: Path, records: list[dict]) -> None:
    """Both independent readers decode every message of the bag, with the expected topics
    and counts; rosbags registers our types from the schemas stored in the file."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    steps = sum(r["steps"] for r in records)
    counts: dict[str, int] = {}
    with bag.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, _ in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    expected_topics = {"/clock", "/world_state", "/episode_result"} | {
        f"/robot_{i}/{name}" for i in range(ROBOTS) for name in ("observation", "command")}
    assert expected_topics <= set(counts), sorted(counts)
    assert ("/comm" in counts) == communicates, sorted(counts)  # K = 0: nothing on the radio
    assert counts["/episode_result"] == len(records)
    for i in range(ROBOTS):  # reliable topics: one observation and one command per step
        assert counts[f"/robot_{i}/observation"] == steps
        assert counts[f"/robot_{i}/command"] == steps
    with AnyReader([bag]) as rosbag:
        decoded: dict[str, int] = {}
        for connection, _, raw in rosbag.messages():
            msg = rosbag.deserialize(raw, connection.msgtype)
            decoded[connection.topic] = decoded.get(connection.topic, 0) + 1
            if connection.topic == "/episode_result":
                assert msg.episode in {r["episode_id"] for r in records}
    assert decoded == counts
