"""The launcher: starts the simulator, one node per robot and the recorder on an isolated ROS
domain, watches them, shows progress and stops everything at the end.

Process mode (default): every node is its own Python process (`hrmr_nodes.node_main`), with
its parameters as ROS parameters.  Single-process mode: all nodes share one executor in this
process (for many robots on a small machine).  Either way the simulator's episodes are the
seeded episodes of `hrmr eval`, and the launcher reads every `EpisodeResult` over DDS.

A robot process that dies once the run has begun does not stop it (the simulator holds that
robot still after its step deadline); the launcher reports it and exits non-zero after the
run.  One that fails before the first step stops the launch (it cannot run).  Ctrl-C,
SIGTERM and SIGHUP all stop the run the same way: SIGINT to every child, which shuts down
cleanly (the recorder closes its file).  Children run in their own process group (a
terminal's Ctrl-C reaches only the launcher, which stops them in order), and every child's
output goes to its own log file in the run's log folder, so a chatty node can never block
on a full pipe; a failed node's last log lines are shown.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rclpy.executors import ExternalShutdownException

from hrmr_nodes.domains import pick_domain_id, ros_environment
from hrmr_nodes.launcher_watch import LAUNCHER_PID_ENV

OUTCOME_NAMES = {0: "success", 1: "collision", 2: "timeout"}


@dataclass
class LaunchConfig:
    """What `hrmr launch` starts.  Scenario values of -1 mean: the scenario's own."""

    policy: Path
    robots: int = -1
    obstacles: int = -1
    static_obstacles: int = -1
    scenario: str = "square_crossing"
    scenario_file: Path | None = None
    scenario_overrides: dict = field(default_factory=dict)
    """scenario parameters applied last (`--set`), nested like the scenario YAML"""
    episodes: int = 3
    seed: int = 0
    first_episode: int = 0
    record: Path | None = None
    single_process: bool = False
    domain_id: int | None = None
    force_domain: bool = False
    """run on `domain_id` even if another participant on this machine uses it"""
    params_file: Path | None = None
    mode: str = "lockstep"
    step_deadline: float = 2.0
    hop_deadline: float = 0.5
    stochastic: bool = False
    safety_filter: int = 0
    """steps the robots' safety filter looks ahead (`policies.safety_filter`; 0: off)"""
    filter_robots: str = "none"
    """robots the safety filter avoids too (`policies.safety_filter.ROBOT_CHOICES`)"""
    filter_until: str = "horizon"
    """the safety filter's lines: over its whole look-ahead, or until a free target
    ("arrival")"""
    timeout_s: float = 3600.0
    quiet: bool = False
    train: bool = False
    steps_per_update: int = 64
    train_output: Path = Path("runs/ros_train.pt")
    policy_version: int = -1  # training: version of `policy` (-1: its update counter)
    log_dir: Path | None = None
    """per-node log files (None: beside the recording as STEM_logs/, else runs/logs/TIME)"""
    insecure: bool = False
    """no keyring: messages are neither signed nor checked (any node on the domain can
    steer the run)"""
    keyring: Path | None = None
    """the run's keyring folder (None: a fresh one in the log folder, unless insecure)"""
    run_id: int = 0
    """this launch's id in every Auth block (0: the keyring's); a fresh one per launch, so
    messages recorded in an earlier launch with the same keyring are refused"""
    groups: int = 1
    """simulator groups (each a simulator and its robots, topics under /env_<k>) feeding one
    trainer; group k runs episodes first_episode + k * episodes onwards"""
    only_group: int | None = None
    """multi-host training: start group `only_group` of `groups` only (its simulator and
    robots); the trainer runs elsewhere (`trainer_only` on another host)"""
    trainer_only: bool = False
    """multi-host training: start the trainer only (reading every group), nothing else"""
    foxglove_port: int | None = None
    """serve the run to Foxglove over WebSocket on this port (None: no live view)"""
    foxglove_host: str = "127.0.0.1"
    paced: bool = True
    """training: each simulator waits for the trainer's next version once it has stepped its
    share of an update (`steps_per_version`).  Unpaced, 4 groups of 3 robots on 2 cores made
    5x what the trainer took in (the rest dropped as stale) and starved its updates"""

    def resolved_log_dir(self) -> Path:
        if self.log_dir is not None:
            return Path(self.log_dir)
        if self.record is not None:
            return Path(self.record).with_name(Path(self.record).stem + "_logs")
        return fresh_log_dir(Path("runs") / "logs")

    def all_group_ids(self) -> list[int]:
        """-1 (no /env_<k> prefix) for one group, else 0..groups-1 (what the trainer reads)."""
        return [-1] if self.groups == 1 and self.only_group is None else list(
            range(self.groups))

    def group_ids(self) -> list[int]:
        """The groups this launch starts a simulator and robots for."""
        if self.trainer_only:
            return []
        return [self.only_group] if self.only_group is not None else self.all_group_ids()

    def result_groups(self) -> list[int]:
        return self.all_group_ids() if self.trainer_only else self.group_ids()

    def total_episodes(self) -> int:
        return self.episodes * len(self.result_groups())

    def expected_episodes(self) -> set[int]:
        return {self.first_episode + max(g, 0) * self.episodes + k
                for g in self.result_groups() for k in range(self.episodes)}

    def simulator_parameters(self, group: int = -1) -> dict:
        return {
            "scenario": self.scenario,
            "scenario_file": str(self.scenario_file or ""),
            "scenario_overrides": json.dumps(self.scenario_overrides),
            "robots": self.robots,
            "obstacles": self.obstacles,
            "static_obstacles": self.static_obstacles,
            "seed": self.seed,
            "first_episode": self.first_episode + max(group, 0) * self.episodes,
            "episodes": self.episodes,
            "group": group,
            "mode": self.mode,
            "step_deadline": self.step_deadline,
            "wait_for_recorder": self.record is not None,
            "result_readers": 1 + (self.record is not None),  # the launcher (+ the recorder)
            "train": self.train,
            "keyring": self.keyring_param(),
            "run_id": self.run_id,
            "steps_per_version": self.steps_per_version(),
        }

    def steps_per_version(self) -> int:
        """Paced training: each group's share of an update, plus the step whose successor
        makes the last one ready and one spare; 0 when not paced."""
        if not (self.train and self.paced) or self.mode != "lockstep":
            return 0  # a real-time simulator steps on its clock: it cannot wait
        return -(-self.steps_per_update // max(self.groups, 1)) + 2

    def resolved_scenario(self):
        """The scenario this launch runs (built-in, file, counts, --set): what the summary
        prints, whatever was left to the scenario's defaults."""
        from sim_node.ros_node import scenario_from_parameters

        return scenario_from_parameters(self.simulator_parameters())

    def recording_description(self) -> dict[str, str]:
        """What a rosbag2 folder's metadata says about the run (its `custom_data`)."""
        from policies.checkpoint import file_sha256

        scenario = self.resolved_scenario()
        return {"scenario": scenario.scenario, "robots": str(scenario.num_robots),
                "obstacles": str(scenario.n_obstacles), "seed": str(self.seed),
                "first_episode": str(self.first_episode), "episodes": str(self.episodes),
                "policy": Path(self.policy).name,
                "policy_sha256": file_sha256(self.policy),
                "secure": str(not self.insecure).lower()}

    def launcher_sets(self) -> dict[str, set[str]]:
        """Per node, the parameters this launch passes itself (a parameters file may set
        only the others)."""
        return {"simulator": set(self.simulator_parameters()),
                "robot_0/robot": set(self.robot_parameters(0, 0.0)),
                "trainer": set(self.trainer_parameters(1))}

    def file_values(self, node: str) -> dict:
        """What `--ros-params` sets for `node` (single-process mode applies it as
        overrides; processes get the file itself)."""
        if self.params_file is None:
            return {}
        from hrmr_nodes.params_file import values_for

        return values_for(self.params_file, node)

    def keyring_param(self) -> str:
        return "" if self.insecure or self.keyring is None else str(self.keyring)

    def robot_parameters(self, robot_id: int, comm_range: float, group: int = -1) -> dict:
        return {
            "robot_id": robot_id,
            "group": group,
            "policy": str(self.policy),
            "deterministic": not (self.stochastic or self.train),
            "hop_deadline": self.hop_deadline,
            "comm_range": comm_range,
            "command_readers": 1 + (self.record is not None),  # the simulator (+ the recorder)
            "seed": self.seed,
            "train": self.train,
            "policy_version": self.policy_version,
            "speed_entropy_weight": _speed_entropy_weight(str(self.policy)) if self.train else -1.0,
            "update_dir": str(Path(self.train_output).resolve().parent) if self.train else "",
            "keyring": self.keyring_param(),
            "run_id": self.run_id,
            "safety_filter": self.safety_filter,
            "filter_robots": self.filter_robots,
            "filter_until": self.filter_until,
            "step_dt": float(self.resolved_scenario().dt) if self.safety_filter else 0.0,
            "goal_distance": (float(self.resolved_scenario().d_min)
                              if self.safety_filter and self.filter_until == "arrival" else 0.0),
        }

    def trainer_parameters(self, robots: int) -> dict:
        return {
            "policy": str(self.policy),
            "output": str(self.train_output),
            "steps_per_update": self.steps_per_update,
            "robots": robots,
            "groups": self.all_group_ids(),
            "inline": self.trainer_only,  # robots on other hosts cannot read its files
            "keyring": self.keyring_param(),
            "run_id": self.run_id,
        }


@dataclass
class LaunchResult:
    records: list[dict] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    domain_id: int = 0
    wall_s: float = 0.0
    interrupted: bool = False
    node_reports: list[str] = field(default_factory=list)
    log_dir: Path | None = None

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return 130
        return 1 if self.failures else 0


def _ros_args(params: dict, namespace: str | None = None, params_file: Path | None = None):
    args = ["--ros-args"]
    if namespace:
        args += ["-r", f"__ns:={namespace}"]
    for name, value in params.items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        elif isinstance(value, str):
            value = json.dumps(value)  # a YAML string, also when empty or numeric-looking
        args += ["-p", f"{name}:={value}"]
    if params_file is not None:
        args += ["--params-file", str(params_file)]
    return args


def _episode_record(msg) -> dict:
    """An EpisodeResult message as the record format of `sim_node.evaluate`."""
    from hrmr_msgs_py.convert import from_msg

    data = from_msg(msg)
    return {
        "episode_id": int(data["episode"]),
        "outcome": OUTCOME_NAMES.get(int(data["outcome"]), "timeout"),
        "steps": int(data["steps"]),
        "episode_reward": float(data["mean_reward"]),
        "arrival_time": [None if t < 0 else float(t) for t in data["arrival_times"]],
        "extra_time": None if data["extra_time"] < 0 and int(data["outcome"]) != 0
        else float(data["extra_time"]),
    }


class _ResultListener:
    """The launcher's own ROS participant: collects EpisodeResults, drives the progress bar."""

    def __init__(self, context, episodes: int, quiet: bool, events: bool = False,
                 expected: set[int] | None = None, keyring: str = "", run_id: int = 0,
                 groups: list[int] | None = None):
        import rclpy
        from hrmr_msgs.msg import EpisodeResult

        from hrmr_msgs_py import topics
        from hrmr_msgs_py.qos import RESULT_QOS

        self.node = rclpy.create_node("launcher", context=context)
        self.executor = _executor(context) if events else (
            rclpy.executors.SingleThreadedExecutor(context=context))
        self.executor.add_node(self.node)
        self.records: list[dict] = []
        self.dropped: Counter = Counter()
        from hrmr_msgs_py.auth import Authenticator, Keyring, Verifier

        self.auth = Authenticator(None, None)
        if keyring:  # results are accepted from the run's simulator only
            self.auth = Authenticator(None, Verifier(Keyring.load(Path(keyring), "launcher"),
                                                     run_id))
        groups = groups or [-1]
        self.expected: set[int] | None = expected
        for group in groups:  # each group's simulator numbers its own messages
            self.auth.subscribe(
                self.node, EpisodeResult,
                topics.group_topic(topics.EPISODE_RESULT, None if group < 0 else group),
                lambda msg, group=group: self._on_result(msg, group), RESULT_QOS,
            )
        from tqdm import tqdm

        self.bar = tqdm(total=episodes, desc="episodes", unit="ep", disable=quiet,
                        dynamic_ncols=True)

    def report(self) -> list[str]:
        """The launcher's own line for the run summary: results it refused, by reason."""
        return [f"launcher: results dropped {dict(self.dropped)}"] if self.dropped else []

    def _on_result(self, msg, group: int = -1) -> None:
        from hrmr_msgs_py.convert import MessageError

        refused = self.auth.check(msg, "simulator", "result" if group < 0 else f"result {group}")
        if refused is not None:
            self.dropped[f"unauthenticated result ({refused})"] += 1
            return
        try:
            record = _episode_record(msg)
        except MessageError as err:  # e.g. a NaN reward: dropped and counted, never fatal
            self.dropped["malformed result"] += 1
            if self.dropped["malformed result"] in (1, 10, 100):
                self.bar.write(f"launcher: dropped a malformed EpisodeResult: {err}")
            return
        if self.expected is not None and record["episode_id"] not in self.expected:
            self.dropped["result for an episode not in this run"] += 1
            return
        if any(r["episode_id"] == record["episode_id"] for r in self.records):
            self.dropped["duplicate result"] += 1
            return
        self.records.append(record)
        successes = sum(r["outcome"] == "success" for r in self.records)
        self.bar.set_postfix(last=record["outcome"], success=f"{successes}/{len(self.records)}")
        self.bar.update(1)
        self.bar.write(f"episode {record['episode_id']}: {record['outcome']} in "
                       f"{record['steps']} steps, reward {record['episode_reward']:.3f}")

    def spin(self, seconds: float) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def close(self) -> None:
        """Shut the executor down first: an EventsExecutor keeps its nodes' handles (and so the
        DDS participant) alive after destroy_node() otherwise."""
        self.bar.close()
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


def _executor(context):
    """The executor of many nodes in one process: rclpy's EventsExecutor (C++ event queue) where
    there is one.  The SingleThreadedExecutor rebuilds its wait set over every entity of every
    node for each callback, which with 20 robot nodes cost more than the robots' own work and
    made their messages miss the hop deadlines (`hrmr bench ros`)."""
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:  # an rclpy without it
        import rclpy

        return rclpy.executors.SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)


def launch(cfg: LaunchConfig) -> LaunchResult:
    """Run the whole system once; returns what happened (never raises for a failed node)."""
    if not Path(cfg.policy).is_file():
        raise FileNotFoundError(f"policy checkpoint {cfg.policy} does not exist")
    if cfg.domain_id is not None and not cfg.force_domain:
        from hrmr_nodes.domains import domain_in_use

        if domain_in_use(cfg.domain_id):  # two runs on one domain read each other's results
            raise ValueError(f"--domain-id {cfg.domain_id}: another ROS participant on this "
                             "machine uses that domain (another run?); pick another, leave it "
                             "out for a free one, or add --force-domain")
    if cfg.params_file is not None:  # before anything starts: one line, not a node's traceback
        from hrmr_nodes.params_file import validate_params_file

        validate_params_file(cfg.params_file, cfg.launcher_sets())
    from policies.checkpoint import CheckpointError
    from policies.controller import load_model

    try:
        load_model(cfg.policy)  # a bad checkpoint fails here, once, naming the parameter
    except CheckpointError as err:
        raise CheckpointError(f"policy: {err}") from err
    if cfg.groups < 1:
        raise ValueError(f"groups must be >= 1, got {cfg.groups}")
    if (cfg.groups > 1 or cfg.only_group is not None or cfg.trainer_only) and cfg.single_process:
        raise ValueError("groups > 1 run one process per node (leave out --single-process)")
    if cfg.only_group is not None and not 0 <= cfg.only_group < cfg.groups:
        raise ValueError(f"group {cfg.only_group} is not one of the {cfg.groups} groups")
    if cfg.trainer_only and (not cfg.train or cfg.only_group is not None):
        raise ValueError("trainer_only is a --train launch of every group (no single group)")
    scenario = cfg.resolved_scenario()  # a bad scenario fails here
    cfg = _with_keyring(cfg, int(scenario.num_robots))
    if cfg.single_process:
        return _launch_single_process(cfg, float(scenario.comm_range))
    return _launch_processes(cfg, float(scenario.comm_range), int(scenario.num_robots))


def _launch_processes(cfg: LaunchConfig, comm_range: float, n: int) -> LaunchResult:
    import rclpy

    from hrmr_msgs_py import topics

    domain_id = cfg.domain_id if cfg.domain_id is not None else pick_domain_id()
    env = ros_environment(domain_id)
    env = {**env, "PYTHONUNBUFFERED": "1",  # log lines reach the file as they are written
           LAUNCHER_PID_ENV: str(os.getpid())}  # the children stop once we are gone
    log_dir = cfg.resolved_log_dir()
    log_dir.mkdir(parents=True, exist_ok=True)
    result = LaunchResult(domain_id=domain_id, log_dir=log_dir)
    python = [sys.executable, "-m"]
    children: dict[str, subprocess.Popen] = {}
    started = time.monotonic()

    def start(name: str, argv: list[str]) -> None:
        with open(log_dir / f"{name}.log", "wb") as log:  # the child keeps its own descriptor
            children[name] = subprocess.Popen(
                python + argv, env=env, stdin=subprocess.DEVNULL, stdout=log,
                stderr=subprocess.STDOUT, start_new_session=True,
            )

    previous = _stop_on_termination_signals()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    listener = _ResultListener(context, cfg.total_episodes(), cfg.quiet,
                               expected=_expected(cfg), keyring=cfg.keyring_param(),
                               run_id=cfg.run_id, groups=cfg.result_groups())
    listener.bar.write(attach_line(domain_id))
    handshake = tempfile.TemporaryDirectory(prefix="hrmr_launch_")
    go = Path(handshake.name) / "start"
    try:
        if cfg.record is not None:
            start("recorder", ["hrmr_nodes.recorder", "--output", str(cfg.record),
                               "--describe", json.dumps(cfg.recording_description())])
        if cfg.foxglove_port is not None:
            start("foxglove", ["hrmr_nodes.foxglove_view", "--host", cfg.foxglove_host,
                               "--port", str(cfg.foxglove_port)])
            listener.bar.write(foxglove_line(cfg.foxglove_host, cfg.foxglove_port))
        if cfg.train and cfg.only_group is not None:  # the trainer runs on another host
            if not _wait_for_trainer(listener, result, lambda: False, cfg.timeout_s):
                listener.bar.write("launcher: no trainer on the domain (start `hrmr launch "
                                   "--train --trainer-only` on its host first); stopping")
                return result
        elif cfg.train and not _start_trainer_process(cfg, n, start, children, listener,
                                                      result):
            tail = "".join(f"\n  | {line}" for line in log_tail(log_dir / "trainer.log"))
            listener.bar.write(f"launcher: the trainer could not start; stopping. Last lines "
                               f"of {log_dir / 'trainer.log'}:{tail}")
            return result
        robot_names = []
        for group in cfg.group_ids():
            for i in range(n):
                name = node_name(f"robot_{i}", group)
                robot_names.append(name)
                ready = ["--ready-file", str(Path(handshake.name) / name),
                         "--comm-readers", str(n)] + (
                    ["--transition-readers", "1"] if cfg.train else [])
                start(name, ["hrmr_nodes.node_main", "robot", *ready] + _ros_args(
                    cfg.robot_parameters(i, comm_range, group),
                    topics.robot_namespace(i, None if group < 0 else group), cfg.params_file))
        # A simulator process starts (imports) alongside the robots; it creates its node once
        # every robot's writers are matched (see node_main), so step 0 loses no message.
        for group in cfg.group_ids():
            start(node_name("simulator", group),
                  ["hrmr_nodes.node_main", "simulator", "--start-file", str(go)]
                  + _ros_args(cfg.simulator_parameters(group),
                              None if group < 0 else f"/env_{group}", cfg.params_file))
        failed = _wait_for_robots(Path(handshake.name), robot_names, children, listener)
        if failed is not None:
            code = children[failed].poll()
            result.failures.append(f"{failed} exited with status {code} before the run began")
            tail = "".join(f"\n  | {line}" for line in log_tail(log_dir / f"{failed}.log"))
            listener.bar.write(f"launcher: {failed} failed before the run began (exit {code}); "
                               f"stopping. Last lines of {log_dir / (failed + '.log')}:{tail}")
            return result
        go.touch()
        while True:
            listener.spin(0.05)
            for name, child in children.items():
                code = child.poll()
                if code is not None and code != 0 and not any(name in f for f in
                                                                result.failures):
                    result.failures.append(f"{name} exited with status {code}")
                    goes_on = ("the run goes on without it" if _role(name) != "simulator"
                               else "the run ends")
                    tail = "".join(f"\n  | {line}" for line in log_tail(log_dir / f"{name}.log"))
                    listener.bar.write(f"launcher: {name} failed (exit {code}); {goes_on}; "
                                       f"last lines of {log_dir / (name + '.log')}:{tail}")
            simulators = [c for name, c in children.items() if _role(name) == "simulator"]
            if not simulators:  # trainer only: until every group's results are in
                if len(listener.records) >= cfg.total_episodes() or children[
                        "trainer"].poll() is not None:
                    end = time.monotonic() + 3.0  # the last transitions, the last update
                    while time.monotonic() < end:
                        listener.spin(0.05)
                    break
            elif any(c.poll() not in (None, 0) for c in simulators) or all(
                    c.poll() is not None for c in simulators):
                end = time.monotonic() + 2.0  # results still in flight
                while len(listener.records) < cfg.total_episodes() and time.monotonic() < end:
                    listener.spin(0.05)
                break
            if time.monotonic() - started > cfg.timeout_s:
                result.failures.append(f"run exceeded its {cfg.timeout_s:.0f} s time limit")
                break
    except (KeyboardInterrupt, ExternalShutdownException):  # Ctrl-C: rclpy may see it first
        result.interrupted = True
    finally:
        result.node_reports = _stop_all(children, result, log_dir) + listener.report()
        result.records = sorted(listener.records, key=lambda r: r["episode_id"])
        listener.close()
        rclpy.try_shutdown(context=context)
        handshake.cleanup()
        _restore_signals(previous)
        result.wall_s = time.monotonic() - started
    if len(result.records) < cfg.total_episodes() and not result.interrupted:
        result.failures.append(
            f"only {len(result.records)} of {cfg.total_episodes()} episode results arrived")
    return result


def node_name(base: str, group: int) -> str:
    """A child's name (its log file): `robot_3`, or `robot_3@env_1` in group 1."""
    return base if group < 0 else f"{base}@env_{group}"


def _role(name: str) -> str:
    return name.split("@")[0]


def fresh_log_dir(parent: Path) -> Path:
    """A new folder named after the time, created here so that two launches started in the
    same second (parallel tests, two terminals) never share one: they once did, and one
    launch's keyring replaced the other's, so a robot found no identity and the run hung."""
    parent.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for attempt in range(1000):
        folder = parent / (stamp if attempt == 0 else f"{stamp}-{attempt}")
        try:
            folder.mkdir()
        except FileExistsError:
            continue
        return folder
    raise RuntimeError(f"no free log folder name under {parent} for {stamp}")


def _wait_for_robots(folder: Path, names: list[str], children: dict[str, subprocess.Popen],
                     listener: _ResultListener, timeout_s: float = 120.0) -> str | None:
    """Until every robot process reports its writers matched (its ready file), one exits, or
    `timeout_s` passes (then the run goes on, as the simulator's own start-up timeout does).
    Returns the name of a node that failed before the run began: a node that cannot start
    (a bad parameter, a keyring without its identity) fails every run it is in, so the run
    stops rather than step every robot through its deadline without it."""
    deadline = time.monotonic() + timeout_s
    while not all((folder / name).exists() for name in names):
        for name, child in children.items():
            code = child.poll()
            if code is not None:
                return name if code != 0 else None  # a clean exit: the main loop sees it
        if time.monotonic() > deadline:
            listener.bar.write(f"launcher: robots not connected after {timeout_s:.0f} s; "
                               "starting anyway")
            return None
        listener.spin(0.05)
    return None


_TERMINATION_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _stop_on_termination_signals() -> dict:
    """SIGTERM and SIGHUP stop the run as Ctrl-C does (children must not be orphaned).
    Only the main thread can install handlers; elsewhere (a test's thread) nothing changes."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, _raise_interrupt) for sig in _TERMINATION_SIGNALS}


def _restore_signals(previous: dict) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def log_tail(path: Path, lines: int = 8, max_bytes: int = 64 * 1024) -> list[str]:
    """The last `lines` lines of a log file (bounded read; [] if it cannot be read)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            text = f.read().decode("utf-8", errors="replace")
    except OSError:
        return []
    return text.splitlines()[-lines:]


def _with_keyring(cfg: LaunchConfig, robots: int) -> LaunchConfig:
    """The run's identities: the user's keyring, a fresh one in the log folder, or none."""
    from dataclasses import replace

    from hrmr_msgs_py.auth import Keyring, create_keyring

    if cfg.insecure:
        return cfg
    identities = keyring_identities(robots)
    run_id = cfg.run_id or secrets.randbits(63) or 1  # hosts of one run share a given one
    if cfg.keyring is not None:
        keyring = Keyring.load(cfg.keyring, master=False)  # KeyringError (a ValueError): one line
        missing = [i for i in identities if i not in keyring.identities]
        if missing:
            raise ValueError(f"--keyring {cfg.keyring}: no key for {', '.join(missing)}")
        return replace(cfg, run_id=run_id)
    log_dir = cfg.resolved_log_dir()
    return replace(cfg, log_dir=log_dir, run_id=run_id,
                   keyring=create_keyring(log_dir / "keyring", identities).resolve())


def keyring_identities(robots: int) -> list[str]:
    """Every node of a run with `robots` robots (per group: groups share the identities)."""
    return ["simulator", "trainer", "launcher", "recorder"] + [f"robot_{i}"
                                                               for i in range(robots)]


def attach_line(domain_id: int) -> str:
    """Printed at the start: how to look at the run while it goes (ros2 CLI, Foxglove)."""
    return (f"ROS domain {domain_id}: attach with ROS_DOMAIN_ID={domain_id} "
            "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (e.g. `ros2 topic echo /robot_0/odom`)")


def foxglove_line(host: str, port: int) -> str:
    return (f"Foxglove live view: ws://{host}:{port} (in Foxglove: Open connection, "
            "Foxglove WebSocket)")


def _expected(cfg: LaunchConfig) -> set[int] | None:
    """The episode ids the simulators run, when the launcher knows them for sure (a
    parameters file may set the simulator's `first_episode` itself)."""
    return None if cfg.params_file is not None else cfg.expected_episodes()


def _stop_all(children: dict[str, subprocess.Popen], result: LaunchResult,
              log_dir: Path) -> list[str]:
    """SIGINT to every child still running (the simulator last, the recorder after the robots),
    then wait; SIGKILL (of the child's whole process group) after 10 s.  Returns the
    children's closing report lines, read from their log files."""
    import os

    order = [n for n in children if _role(n).startswith("robot_")] + [
        n for role in ("trainer", "simulator", "recorder", "foxglove")
        for n in children if _role(n) == role]
    for name in order:
        if children[name].poll() is None:
            children[name].send_signal(signal.SIGINT)
    reports = []
    for name in order:
        child = children[name]
        try:
            child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, signal.SIGKILL)
            child.wait()
            result.failures.append(f"{name} did not stop within 10 s and was killed")
        lines = log_tail(log_dir / f"{name}.log", lines=200)
        role = _role(name)
        reports += [name + line[len(role):] for line in lines
                    if line.startswith((f"{role}:", "recorder:"))]
        errors = [line for line in lines if "error" in line.lower() or "Traceback" in line]
        if child.returncode not in (0, -signal.SIGINT) and errors:
            reports.append(f"{name}: " + errors[-1])
    return reports


@functools.lru_cache(maxsize=8)
def _speed_entropy_weight(policy: str) -> float:
    """The recipe's speed-entropy weight, which the trainer reads from the same checkpoint:
    robots given a model without its checkpoint (one process) must report entropy alike."""
    from policies.checkpoint import load_checkpoint
    from policies.config import recipe_speed_entropy_weight

    return recipe_speed_entropy_weight(load_checkpoint(policy))


def _start_trainer_process(cfg, n, start, children, listener, result) -> bool:
    """Training: the trainer process first, and its subscriptions discovered (it announces
    itself with its PolicyUpdate publisher) before any robot can publish a transition."""

    start("trainer", ["hrmr_nodes.trainer_node"] + _ros_args(cfg.trainer_parameters(n), None,
                                                              cfg.params_file))
    return _wait_for_trainer(listener, result, lambda: children["trainer"].poll() is not None,
                             60.0)


def _wait_for_trainer(listener, result, died, timeout_s: float) -> bool:
    """Until the trainer's PolicyUpdate publisher is discovered (here or on another host)."""
    from hrmr_msgs_py import topics

    deadline = time.monotonic() + timeout_s
    while listener.node.count_publishers(topics.POLICY_UPDATE) == 0:
        if died() or time.monotonic() > deadline:
            result.failures.append("trainer did not come up")
            return False
        listener.spin(0.05)
    return True


def _launch_single_process(cfg: LaunchConfig, comm_range: float) -> LaunchResult:
    import rclpy
    import torch
    from rclpy.parameter import Parameter

    from hrmr_nodes.recorder import RecorderNode
    from hrmr_nodes.robot_node import RobotNode
    from policies.controller import load_model
    from sim_node.ros_node import SimulatorNode

    torch.set_num_threads(1)
    domain_id = cfg.domain_id if cfg.domain_id is not None else pick_domain_id()
    result = LaunchResult(domain_id=domain_id)
    args = ["hrmr"] + (["--ros-args", "--params-file", str(cfg.params_file)]
                       if cfg.params_file else [])
    context = rclpy.Context()
    rclpy.init(args=args, context=context, domain_id=domain_id)
    started = time.monotonic()
    model, checkpoint = load_model(cfg.policy)
    if cfg.train and cfg.policy_version < 0:
        from dataclasses import replace

        cfg = replace(cfg, policy_version=int(checkpoint["counters"]["update"]))
    nodes = []
    listener = _ResultListener(context, cfg.episodes, cfg.quiet, events=True,
                               expected=_expected(cfg), keyring=cfg.keyring_param(),
                               run_id=cfg.run_id)
    listener.bar.write(attach_line(domain_id))
    try:
        recorder = None
        if cfg.record is not None:
            recorder = RecorderNode(cfg.record, context=context,
                                    description=cfg.recording_description())
            nodes.append(recorder)
        if cfg.foxglove_port is not None:
            from hrmr_nodes.foxglove_view import FoxgloveViewNode

            view = FoxgloveViewNode(cfg.foxglove_host, cfg.foxglove_port, context=context)
            nodes.append(view)
            listener.bar.write(foxglove_line(cfg.foxglove_host, view.port))
        sim = SimulatorNode(
            [Parameter(k, value=v) for k, v in {**cfg.file_values("simulator"),
                                                **cfg.simulator_parameters()}.items()],
            context=context,
        )
        if cfg.train:
            from hrmr_nodes.trainer_node import TrainerNode

            nodes.append(TrainerNode([Parameter(k, value=v) for k, v in {
                **cfg.file_values("trainer"),
                **cfg.trainer_parameters(sim.config.num_robots)}.items()], context=context))
        for i in range(sim.config.num_robots):
            params = {**cfg.file_values(f"robot_{i}/robot"), **cfg.robot_parameters(i, comm_range)}
            params.pop("robot_id")
            nodes.append(RobotNode(
                robot_id=i, model=model, context=context,
                parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
            ))
        nodes.append(sim)
        for node in nodes:
            listener.executor.add_node(node)
        while not sim.finished:
            listener.spin(0.05)
            if time.monotonic() - started > cfg.timeout_s:
                result.failures.append(f"run exceeded its {cfg.timeout_s:.0f} s time limit")
                break
        end = time.monotonic() + 2.0
        while not _all_delivered(listener, recorder, cfg.episodes) and time.monotonic() < end:
            listener.spin(0.05)
        if cfg.train:  # the last transitions (terminal observations) reach the trainer
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                listener.spin(0.05)
    except (KeyboardInterrupt, ExternalShutdownException):  # Ctrl-C: rclpy may see it first
        result.interrupted = True
    finally:
        from hrmr_nodes.node_main import report_line

        for node in nodes:
            if hasattr(node, "finish"):  # the trainer: its running update ends, is counted
                node.finish()
        result.node_reports = [line for node in nodes if (line := report_line(node))]
        result.node_reports += [node.summary_line() for node in nodes
                                if hasattr(node, "summary_line")] + listener.report()
        listener.executor.shutdown(timeout_sec=1.0)  # it holds the nodes' handles
        for node in nodes:
            if hasattr(node, "close"):
                node.close()
            node.destroy_node()
        result.records = sorted(listener.records, key=lambda r: r["episode_id"])
        listener.close()
        rclpy.try_shutdown(context=context)
        result.wall_s = time.monotonic() - started
    return result


def _all_delivered(listener: _ResultListener, recorder, episodes: int) -> bool:
    """Every episode result reached the launcher and, when recording, the bag."""
    from hrmr_msgs_py import topics

    recorded = recorder is None or recorder.bag.count(
        topics.group_topic(topics.EPISODE_RESULT)) >= episodes
    return len(listener.records) >= episodes and recorded


def metrics_of(records: list[dict]) -> dict:
    from sim_node.evaluate import compute_metrics

    return compute_metrics(records)


def write_results(path: Path, cfg: LaunchConfig, result: LaunchResult) -> None:
    """The run's metrics and records as JSON, written atomically."""
    data = {
        "metrics": metrics_of(result.records),
        "records": result.records,
        "failures": result.failures,
        "domain_id": result.domain_id,
        "wall_s": round(result.wall_s, 3),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.__dict__.items()},
        "scenario": cfg.resolved_scenario().to_dict(),  # what ran, defaults resolved
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=lambda o: o.item()
                              if isinstance(o, np.generic) else str(o)) + "\n")
    tmp.replace(path)
