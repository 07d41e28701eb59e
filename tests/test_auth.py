"""Message authentication (issue 13): signatures, senders per topic, runs, replays; and a run
that forgeries from inside the domain do not change."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from hrmr_msgs_py.auth import Keyring, KeyringError, Signer, Verifier, create_keyring
from hrmr_nodes.launcher import keyring_identities

HRMR = [sys.executable, "-m", "hrmr_nodes.cli"]


def _command(speed: float = 0.1):
    from hrmr_msgs.msg import RobotCommand

    msg = RobotCommand()
    msg.robot_id, msg.speed = 0, speed
    return msg


def _received(wire: bytes) -> tuple:
    """What a receiver in another process gets: the message and the bytes it came as."""
    from hrmr_msgs.msg import RobotCommand
    from rclpy.serialization import deserialize_message

    return deserialize_message(wire, RobotCommand), wire


def _plain(msg) -> tuple:
    from rclpy.serialization import serialize_message

    return _received(serialize_message(msg))


def test_verifier_refuses_each_kind_of_forgery(tmp_path):
    ring = create_keyring(tmp_path / "k", ["simulator", "robot_0", "robot_1"])
    other = create_keyring(tmp_path / "other", ["simulator", "robot_0"])
    robot0 = Signer(Keyring.load(ring, "robot_0"))
    robot1 = Signer(Keyring.load(ring, "robot_1"))
    simulator = Verifier(Keyring.load(ring, "simulator"))

    good = _received(robot0.sign(_command(), ["simulator"]))
    assert simulator.check(*good, "robot_0", "command 0") is None
    assert simulator.check(*good, "robot_0", "command 0") == "replayed"
    assert simulator.check(*_plain(_command()), "robot_0") == "unsigned"
    # an insider with robot_1's key can neither command robot_0 under its own name ...
    assert simulator.check(*_received(robot1.sign(_command(), ["simulator"])), "robot_0") == (
        "sender not allowed here")
    # ... nor under robot_0's: it does not hold the key of the link robot_0 <-> simulator
    posing, wire = _received(robot1.sign(_command(), ["simulator"]))
    posing.auth.sender = "robot_0"
    assert simulator.check(*_plain(posing), "robot_0") == "bad tag"
    foreign = _received(Signer(Keyring.load(other, "robot_0")).sign(_command(), ["simulator"]))
    assert simulator.check(*foreign, "robot_0") == "other run"
    tampered, wire = _received(robot0.sign(_command(0.1), ["simulator"]))
    tampered.speed = 0.2  # the message changed, the tag kept
    assert simulator.check(*_plain(tampered), "robot_0") == "bad tag"
    flipped = bytearray(wire)
    flipped[30] ^= 1  # one bit of the bytes as sent
    assert simulator.check(*_received(bytes(flipped)), "robot_0") == "bad tag"
    to_robot1 = _received(robot0.sign(_command(), ["robot_1"]))
    assert simulator.check(*to_robot1, "robot_0") == "not addressed here"
    to_nobody = _received(robot0.sign(_command(), []))  # e.g. a robot with no neighbours
    assert simulator.check(*to_nobody, "robot_0") == "not addressed here"
    assert dict(simulator.rejected) == {"replayed": 1, "unsigned": 1, "other run": 1,
                                        "sender not allowed here": 1, "bad tag": 3,
                                        "not addressed here": 2}
    # the whole keyring (bag verify) checks every receiver's tag and learns the run id
    whole = Verifier(Keyring.load(ring), run_id=None)
    assert whole.check(*_received(robot0.sign(_command(), ["simulator", "robot_1"])),
                       "robot_0") is None
    assert whole.check(*foreign, "robot_0") == "other run"


def test_tags_are_standard_hmac_sha256_of_the_body_for_each_receivers_key(tmp_path):
    """The keyed HMACs the signer caches give each receiver the tag of its own link key,
    the same bytes as a one-shot HMAC-SHA256 (a bag verifier elsewhere needs no cache)."""
    import hmac

    from hrmr_msgs_py.auth import TAG_BYTES

    folder = create_keyring(tmp_path / "keys", ["simulator", "robot_0", "robot_1"])
    signer = Signer(Keyring.load(folder, "robot_0"))
    links = signer.keyring.links
    for speed in (0.1, 0.2):  # twice: the second time the keyed states come from the cache
        msg = _command(speed)
        wire = signer.sign(msg, ["simulator", "robot_1"])  # the tags are its last bytes
        body, tags = wire[:-2 * TAG_BYTES], wire[-2 * TAG_BYTES:]
        for index, receiver in enumerate(["simulator", "robot_1"]):
            expected = hmac.digest(links[receiver], body, hashlib.sha256)
            assert tags[index * TAG_BYTES:(index + 1) * TAG_BYTES] == expected
    assert links["simulator"] != links["robot_1"]


def test_link_keys_are_per_pair_and_a_restarted_sender_continues(tmp_path):
    ring = create_keyring(tmp_path / "k", ["simulator", "robot_0", "robot_1"])
    robot0, robot1 = Keyring.load(ring, "robot_0"), Keyring.load(ring, "robot_1")
    master = Keyring.load(ring)
    assert robot0.key("robot_0", "robot_1") == robot1.key("robot_0", "robot_1") == master.key(
        "robot_1", "robot_0")
    assert robot0.key("robot_1", "simulator") is None  # not its link
    assert robot0.key("robot_0", "simulator") != robot1.key("robot_1", "simulator")
    simulator = Verifier(Keyring.load(ring, "simulator"))
    first = Signer(robot0)
    assert simulator.check(*_received(first.sign(_command(), ["simulator"])), "robot_0") is None
    restarted = Signer(Keyring.load(ring, "robot_0"))  # e.g. a node restarted by its launcher
    assert simulator.check(*_received(restarted.sign(_command(), ["simulator"])),
                           "robot_0") is None


def test_keyring_files_are_private_and_checked(tmp_path):
    ring = create_keyring(tmp_path / "k", ["simulator", "robot_0"])
    assert (ring / "robot_0.key").stat().st_mode & 0o777 == 0o600
    (ring / "robot_0.key").chmod(0o644)
    with pytest.raises(KeyringError, match="readable by others"):
        Keyring.load(ring, "robot_0")
    with pytest.raises(KeyringError, match="cannot read public.json"):
        Keyring.load(tmp_path / "nothing")
    (ring / "simulator.key").write_text("{}")
    with pytest.raises(KeyringError, match="not a link-key file"):
        Keyring.load(ring, "simulator")
    with pytest.raises(KeyringError, match="no identity trainer"):
        Keyring.load(ring, "trainer")


class Rogue:
    """A node on the run's domain that forges every kind of message, with no key and with
    robot_2's key (an insider), replays genuine messages as it hears them, and replays the
    messages recorded in an earlier launch of the same keyring."""

    def __init__(self, domain: int, insider: Signer, recorded: list[tuple[str, object, bytes]]):
        import rclpy
        from hrmr_msgs.msg import CommMessage, EpisodeResult, Observation, RobotCommand

        from hrmr_msgs_py import topics
        from hrmr_msgs_py.qos import COMM_QOS, CONTROL_QOS, RESULT_QOS

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("rogue", context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.insider, self.recorded, self.heard = insider, list(recorded), []
        self.old_runs = {int(msg.auth.run_id) for _kind, msg, _wire in recorded}
        self.dim = next(len(msg.query) for kind, msg, _ in recorded if kind == "comm")
        self.seen: set[tuple] = set()  # what we replay we hear again: act on it once
        self.run_id_learned = False
        self.next_replay = 0.0
        self.pubs = {
            "command": self.node.create_publisher(
                RobotCommand, topics.robot_topic(0, topics.COMMAND), CONTROL_QOS),
            "observation": self.node.create_publisher(
                Observation, topics.robot_topic(0, topics.OBSERVATION), CONTROL_QOS),
            "comm": self.node.create_publisher(CommMessage, topics.group_topic(topics.COMM),
                                               COMM_QOS),
            "result": self.node.create_publisher(
                EpisodeResult, topics.group_topic(topics.EPISODE_RESULT), RESULT_QOS),
        }
        for kind, cls, topic, qos in (
                ("command", RobotCommand, topics.robot_topic(0, topics.COMMAND), CONTROL_QOS),
                ("observation", Observation, topics.robot_topic(0, topics.OBSERVATION),
                 CONTROL_QOS),
                ("comm", CommMessage, topics.group_topic(topics.COMM), COMM_QOS)):
            self.node.create_subscription(  # raw: a replay is the bytes as they were sent
                cls, topic, lambda w, k=kind, c=cls: self._hear(k, c, w), qos, raw=True)

    def _hear(self, kind: str, cls: type, wire: bytes) -> None:
        from rclpy.serialization import deserialize_message

        msg = deserialize_message(wire, cls)
        key = (kind, msg.auth.sender, int(msg.auth.seq))
        if not msg.auth.tag or msg.auth.sender == "robot_2" or key in self.seen or int(
                msg.auth.run_id) in self.old_runs:
            return  # one of ours
        self.seen.add(key)
        if not self.run_id_learned:  # the run id travels in the clear: an insider learns it
            self.insider.run_id, self.run_id_learned = int(msg.auth.run_id), True
        self.heard.append((kind, msg, wire))

    def attack(self) -> None:
        """One round: forge, replay what was heard since the last round, replay recorded."""
        from hrmr_msgs.msg import CommMessage, EpisodeResult, Observation, RobotCommand

        self.executor.spin_once(timeout_sec=0.005)
        heard, self.heard = self.heard, []
        for kind, msg, wire in heard:
            self.pubs[kind].publish(wire)  # live replay: the same message once more
            forged = []
            if kind == "command":
                cmd = RobotCommand()
                cmd.robot_id, cmd.episode, cmd.step = 0, msg.episode, msg.step + 1
                cmd.heading_change = 1.04
                forged.append((cmd, ["simulator"]))
                res = EpisodeResult()
                res.episode, res.outcome, res.steps, res.mean_reward = msg.episode, 0, 1, 50.0
                forged.append((res, ["launcher"]))
            elif kind == "observation":
                obs = Observation()
                obs.ego.id, obs.episode, obs.step, obs.step_limit = 0, msg.episode, msg.step, 99
                obs.v_pref, obs.max_turn = 0.2, 1.0
                forged.append((obs, ["robot_0"]))
                # robot_0's radio message of this step, forged as robot_1 starts waiting for
                # it: the observations are reliable, so this does not hang on hearing /comm
                comm = CommMessage()
                comm.sender_id, comm.episode, comm.step, comm.hop = 0, msg.episode, msg.step, 0
                comm.query = comm.key = comm.value = [9.0] * self.dim
                forged.append((comm, ["robot_1"]))
            elif kind == "comm" and msg.sender_id == 0:  # posing as robot_0 towards robot_1
                for step, hop in ((msg.step, msg.hop), (msg.step, msg.hop + 1),
                                  (msg.step + 1, 0)):
                    comm = CommMessage()
                    comm.sender_id, comm.episode, comm.step, comm.hop = 0, msg.episode, step, hop
                    comm.sender_position = msg.sender_position
                    comm.query = comm.key = comm.value = [9.0] * len(msg.query)
                    forged.append((comm, ["robot_1"]))
            for message, receivers in forged:
                topic = {RobotCommand: "command", Observation: "observation",
                         CommMessage: "comm", EpisodeResult: "result"}[type(message)]
                self.pubs[topic].publish(message)  # no key at all
                if self.run_id_learned:
                    self.pubs[topic].publish(self.insider.sign(message, receivers))
        # discovery done: an earlier launch's genuine messages, paced (a flood of the
        # best-effort radio channel is denial of service, which tags cannot stop: genuine
        # messages lost in it would change the outcome this test compares)
        if self.run_id_learned and time.monotonic() >= self.next_replay:
            for kind, _msg, wire in self.recorded[:4]:
                self.pubs[kind].publish(wire)
            del self.recorded[:4]
            self.next_replay = time.monotonic() + 0.02

    def close(self) -> None:
        import rclpy

        rclpy.try_shutdown(context=self.context)


def _recorded_messages(bag) -> list[tuple[str, object, bytes]]:
    """The genuine commands, observations and radio messages of robot_0 in a bag, as sent."""
    from hrmr_msgs.msg import CommMessage, Observation, RobotCommand
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    kinds = {"/robot_0/command": ("command", RobotCommand),
             "/robot_0/observation": ("observation", Observation),
             "/comm": ("comm", CommMessage)}
    out = []
    with open(bag, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=list(kinds)):
            kind, cls = kinds[channel.topic]
            out.append((kind, deserialize_message(message.data, cls), message.data))
    return out


@pytest.mark.slow
def test_forgeries_and_replays_change_nothing(tmp_path, ros_domain):
    """Every forgery of issue 13 from inside the domain: commands, observations, radio
    messages and results, with no key and with robot_2's key; genuine messages replayed live
    and from an earlier launch's recording.  All are dropped and counted by reason, and the
    run is the clean run's, result for result."""
    from tests.test_ros_robustness import _descendants, _end, _scenario_file, write_policy

    policy = write_policy(tmp_path / "p.pt", hops=1)
    scenario = _scenario_file(tmp_path / "s.yaml", 60)
    # every robot a radio neighbour of every other at every step: a forgery for the current
    # step then passes the cheap routing filter (which drops, as "sender not a neighbour",
    # what comes from a robot out of range) and must be refused by the tag check itself
    scenario.write_text(scenario.read_text() + "comm_range: 10.0\n")
    ring = create_keyring(tmp_path / "ring", keyring_identities(3))
    insider = Signer(Keyring.load(ring, "robot_2"))

    def run(name: str, recorded: list | None) -> tuple[dict, str]:
        """recorded None: a clean run; else one attacked by a rogue replaying `recorded`."""
        results = tmp_path / f"{name}.json"
        launcher = subprocess.Popen(
            HRMR + ["launch", "--policy", str(policy), "--robots", "3", "--obstacles", "1",
                    "--scenario-file", str(scenario), "--episodes", "1", "--seed", "7",
                    "--domain-id", str(ros_domain), "--no-progress", "--json", str(results),
                    "--keyring", str(ring), "--step-deadline", "30", "--hop-deadline", "10",
                    "--record", str(tmp_path / f"{name}.mcap")],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        rogue = None
        try:
            if recorded is not None:
                end = time.monotonic() + 90
                while len(_descendants(launcher.pid)) < 5:
                    assert time.monotonic() < end and launcher.poll() is None
                    time.sleep(0.1)
                rogue = Rogue(ros_domain, insider, recorded)  # after the launcher's domain check
                while launcher.poll() is None and time.monotonic() < end + 60:
                    rogue.attack()
            out, _ = launcher.communicate(timeout=120)
        finally:
            if rogue is not None:
                rogue.close()
            _end(launcher)
        assert launcher.returncode == 0, out
        (record,) = json.loads(results.read_text())["records"]
        return record, out

    clean, _ = run("clean", None)
    recorded = _recorded_messages(tmp_path / "clean.mcap")
    assert len(recorded) > 100
    attacked, out = run("attacked", recorded)
    assert attacked == clean, out
    assert np.isfinite(clean["episode_reward"]) and clean["episode_reward"] != 50.0
    lines = {line.split(":")[0]: line for line in out.splitlines()
             if line.startswith(("simulator:", "robot_0:", "robot_1:", "launcher: results"))}
    expected = {
        "simulator": ["(unsigned)", "(sender not allowed here)", "(replayed)", "(other run)"],
        "robot_0": ["unauthenticated observation (unsigned)",
                    "unauthenticated observation (sender not allowed here)",
                    "unauthenticated observation (replayed)",
                    "unauthenticated observation (other run)"],
        # replayed radio messages are for a step already over ("stale message") or refused
        # as "replayed", depending on when they land: the outcome shows they changed nothing
        "robot_1": ["unauthenticated message (unsigned)",
                    "unauthenticated message (sender not allowed here)"],
        "launcher": ["unauthenticated result (unsigned)",
                     "unauthenticated result (sender not allowed here)"],
    }
    for node, reasons in expected.items():
        for reason in reasons:
            assert reason in lines.get(node, ""), (node, reason, lines.get(node))


@pytest.mark.slow
def test_recorded_bag_verifies_against_its_keyring_only(tmp_path, ros_domain):
    import os
    import pstats

    from tests.test_ros_robustness import _scenario_file, write_policy

    policy = write_policy(tmp_path / "p.pt", hops=1)
    bag = tmp_path / "run"  # a rosbag2 folder
    profiles = tmp_path / "profiles"  # (and each node profiles itself when asked to)
    out = subprocess.run(HRMR + [
        "launch", "--policy", str(policy), "--robots", "2", "--obstacles", "1",
        "--scenario-file", str(_scenario_file(tmp_path / "s.yaml", 20)), "--episodes", "2",
        "--domain-id", str(ros_domain), "--no-progress", "--record", str(bag)],
        capture_output=True, text=True, timeout=180,
        env={**os.environ, "HRMR_PROFILE_DIR": str(profiles)})
    assert out.returncode == 0, out.stdout + out.stderr
    _assert_one_sim_timeline(bag / "run_0.mcap")
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:  # the metadata names the run
        custom = reader.storage.metadata.custom
        assert reader.ros_distro == "jazzy"
    assert custom["seed"] == "0" and custom["robots"] == "2" and custom["episodes"] == "2"
    assert custom["policy_sha256"] == hashlib.sha256(policy.read_bytes()).hexdigest()
    for node in ("simulator", "robot_0", "robot_1"):
        calls = pstats.Stats(str(profiles / f"{node}.prof")).stats
        assert any("spin_once" in name for (_f, _l, name) in calls), node
    keyring = tmp_path / "run_logs" / "keyring"
    ok = subprocess.run(HRMR + ["bag", "verify", str(bag), "--keyring", str(keyring)],
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "every signed message verified" in ok.stdout
    assert "/robot_0/command: ok " in ok.stdout
    assert re.search(r"^/comm: (addressed to nobody \d+, )?ok \d+$", ok.stdout, re.M), ok.stdout
    other = create_keyring(tmp_path / "other", ["simulator", "robot_0", "robot_1"])
    bad = subprocess.run(HRMR + ["bag", "verify", str(bag), "--keyring", str(other)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "bad tag" in bad.stdout


def _assert_one_sim_timeline(bag) -> None:
    """Issue 14: /clock went back to 0 at every episode and log times were wall time (a bag
    played back 6x too fast).  Now /clock grows across episodes and log times are sim time."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    clocks, log_times, episodes = [], [], set()
    with open(bag, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            log_times.append(message.log_time)
            if channel.topic == "/clock":
                clocks.append(decoded.clock.sec * 1_000_000_000 + decoded.clock.nanosec)
            elif channel.topic == "/world_state":
                episodes.add(decoded.episode)
    assert len(episodes) == 2 and len(clocks) > 20
    assert all(b > a for a, b in zip(clocks, clocks[1:], strict=False)), "clock went back"
    assert max(log_times) <= clocks[-1] and max(log_times) >= clocks[len(clocks) // 2]


def test_every_message_type_is_tagged_and_checked_as_sent(tmp_path):
    """The tags are the last field of each type, but the serialiser may leave slack after
    them (an Observation: 8-16 bytes, not zeroed): each type round-trips; a byte flipped in
    the payload is refused, one flipped in the slack changes nothing a receiver reads."""
    from rclpy.serialization import deserialize_message

    from hrmr_msgs_py.convert import to_msg
    from hrmr_msgs_py.samples import MESSAGE_TYPES, message_class, sample_data

    ring = create_keyring(tmp_path / "k", ["simulator", "robot_0"])
    signer = Signer(Keyring.load(ring, "simulator"))
    verifier = Verifier(Keyring.load(ring, "robot_0"))
    rng = np.random.default_rng(0)
    typestore = _rosbags_typestore()
    tagged = [name for name in MESSAGE_TYPES if "auth" in message_class(name)
              .get_fields_and_field_types()]
    assert {"Observation", "CommMessage", "RobotCommand", "PolicyUpdate"} <= set(tagged)
    for name in tagged:
        cls = message_class(name)
        data = sample_data(cls, rng, rows=3)
        data.pop("auth")
        wire = signer.sign(to_msg(cls, data), ["robot_0"])
        assert verifier.check(deserialize_message(wire, cls), wire, "simulator", name) is None
        # exactly the message, as rosbags (which allows 3 bytes of padding) reads it
        assert typestore.deserialize_cdr(wire, f"hrmr_msgs/msg/{name}") is not None
        checked = 0
        for index in (len(wire) // 3, len(wire) // 2, len(wire) - 1):
            bad = bytearray(signer.sign(to_msg(cls, data), ["robot_0"]))
            bad[index] ^= 0x40
            try:
                received = deserialize_message(bytes(bad), cls)
            except Exception:  # noqa: BLE001 - refused before any check (a length broke)
                continue
            assert verifier.check(received, bytes(bad), "simulator", name) is not None, (
                name, index)
            checked += 1
        assert checked >= 1, name  # the last byte is a tag byte: it always deserialises


def _rosbags_typestore():
    """rosbags' own CDR reader, with our message definitions registered."""
    from pathlib import Path

    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(Path("ros_ws/src/hrmr_msgs/msg").glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"hrmr_msgs/msg/{path.stem}"))
    store.register(types)
    return store
