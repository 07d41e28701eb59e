"""Message authentication (issue 13): signatures, senders per topic, runs, replays; and a run
that forgeries from inside the domain do not change."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from hrmr_msgs_py.auth import Keyring, KeyringError, Signer, Verifier, create_keyring

HRMR = [sys.executable, "-m", "hrmr_nodes.cli"]


def _command(speed: float = 0.1):
    from hrmr_msgs.msg import RobotCommand

    msg = RobotCommand()
    msg.robot_id, msg.speed = 0, speed
    return msg


def _roundtrip(msg):
    """What a receiver in another process gets."""
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


def test_verifier_refuses_each_kind_of_forgery(tmp_path):
    ring = create_keyring(tmp_path / "k", ["simulator", "robot_0", "robot_1"])
    other = create_keyring(tmp_path / "other", ["robot_0"])
    robot0 = Signer(Keyring.load(ring, "robot_0"))
    robot1 = Signer(Keyring.load(ring, "robot_1"))
    verifier = Verifier(Keyring.load(ring))

    good = _roundtrip(robot0.sign(_command()))
    assert verifier.check(good, "robot_0", "command 0") is None
    assert verifier.check(_roundtrip(good), "robot_0", "command 0") == "replayed"
    assert verifier.check(_roundtrip(_command()), "robot_0") == "unsigned"
    assert verifier.check(_roundtrip(robot1.sign(_command())), "robot_0") == (
        "sender not allowed here")  # an insider with robot_1's key cannot command robot_0
    foreign = Signer(Keyring.load(other, "robot_0")).sign(_command())
    assert verifier.check(_roundtrip(foreign), "robot_0") == "other run"
    tampered = robot0.sign(_command(0.1))
    tampered.speed = 0.2
    assert verifier.check(_roundtrip(tampered), "robot_0") == "bad signature"
    assert dict(verifier.rejected) == {"replayed": 1, "unsigned": 1, "other run": 1,
                                       "sender not allowed here": 1, "bad signature": 1}


def test_keyring_files_are_private_and_checked(tmp_path):
    ring = create_keyring(tmp_path / "k", ["simulator", "robot_0"])
    assert (ring / "robot_0.key").stat().st_mode & 0o777 == 0o600
    (ring / "robot_0.key").chmod(0o644)
    with pytest.raises(KeyringError, match="readable by others"):
        Keyring.load(ring, "robot_0")
    with pytest.raises(KeyringError, match="cannot read public.json"):
        Keyring.load(tmp_path / "nothing")


@pytest.mark.slow
def test_forged_commands_and_results_change_nothing(tmp_path, ros_domain):
    """A rogue node with robot_1's key (an insider) and one with no key at all forge robot_0's
    commands and the episode result: all are dropped and counted, and the run is the clean
    run's, result for result."""
    import rclpy
    from hrmr_msgs.msg import EpisodeResult, RobotCommand

    from hrmr_msgs_py import topics
    from hrmr_msgs_py.qos import CONTROL_QOS, RESULT_QOS
    from tests.test_ros_robustness import _descendants, _end, _scenario_file, write_policy

    policy = write_policy(tmp_path / "p.pt", hops=1)
    scenario = _scenario_file(tmp_path / "s.yaml", 60)
    ring = create_keyring(tmp_path / "ring", ["simulator", "trainer", "robot_0", "robot_1"])
    insider = Signer(Keyring.load(ring, "robot_1"))

    def run(name: str, rogue: bool) -> tuple[dict, str]:
        results = tmp_path / f"{name}.json"
        launcher = subprocess.Popen(
            HRMR + ["launch", "--policy", str(policy), "--robots", "2", "--obstacles", "1",
                    "--scenario-file", str(scenario), "--episodes", "1", "--seed", "7",
                    "--domain-id", str(ros_domain), "--quiet", "--results", str(results),
                    "--keyring", str(ring), "--step-deadline", "30", "--hop-deadline", "10"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        context = None
        try:
            if rogue:
                end = time.monotonic() + 90
                while len(_descendants(launcher.pid)) < 3:
                    assert time.monotonic() < end and launcher.poll() is None
                    time.sleep(0.1)
                context = rclpy.Context()
                rclpy.init(context=context, domain_id=ros_domain)
                node = rclpy.create_node("rogue", context=context)
                pub_cmd = node.create_publisher(RobotCommand, topics.robot_topic(
                    0, topics.COMMAND), CONTROL_QOS)
                pub_res = node.create_publisher(EpisodeResult, topics.group_topic(
                    topics.EPISODE_RESULT), RESULT_QOS)
                step = 0
                while launcher.poll() is None and time.monotonic() < end + 60:
                    for signer in (None, insider):
                        cmd = RobotCommand()
                        cmd.robot_id, cmd.step, cmd.heading_change = 0, step % 60, 1.04
                        pub_cmd.publish(cmd if signer is None else signer.sign(cmd))
                        res = EpisodeResult()
                        res.episode, res.outcome, res.steps, res.mean_reward = 0, 0, 1, 50.0
                        pub_res.publish(res if signer is None else signer.sign(res))
                    step += 1
                    time.sleep(0.01)
            out, _ = launcher.communicate(timeout=120)
        finally:
            if context is not None:
                rclpy.try_shutdown(context=context)
            _end(launcher)
        assert launcher.returncode == 0, out
        (record,) = json.loads(results.read_text())["records"]
        return record, out

    clean, _ = run("clean", rogue=False)
    attacked, out = run("attacked", rogue=True)
    assert attacked == clean
    sim = next(line for line in out.splitlines() if line.startswith("simulator:"))
    assert "unauthenticated (unsigned)" in sim and "unauthenticated (sender not allowed" in sim
    assert np.isfinite(clean["episode_reward"]) and clean["episode_reward"] != 50.0


@pytest.mark.slow
def test_recorded_bag_verifies_against_its_keyring_only(tmp_path, ros_domain):
    from tests.test_ros_robustness import _scenario_file, write_policy

    policy = write_policy(tmp_path / "p.pt", hops=1)
    bag = tmp_path / "run.mcap"
    out = subprocess.run(HRMR + [
        "launch", "--policy", str(policy), "--robots", "2", "--obstacles", "1",
        "--scenario-file", str(_scenario_file(tmp_path / "s.yaml", 20)), "--episodes", "1",
        "--domain-id", str(ros_domain), "--quiet", "--record", str(bag)],
        capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    keyring = tmp_path / "run_logs" / "keyring"
    ok = subprocess.run(HRMR + ["bag", "verify", str(bag), "--keyring", str(keyring)],
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "every signed message verified" in ok.stdout
    assert "/robot_0/command: ok " in ok.stdout and "/comm: ok " in ok.stdout
    other = create_keyring(tmp_path / "other", ["simulator", "robot_0", "robot_1"])
    bad = subprocess.run(HRMR + ["bag", "verify", str(bag), "--keyring", str(other)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "other run" in bad.stdout
