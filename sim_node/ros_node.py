"""The simulator node: the batched core (one live episode at a time) behind ROS 2 topics.

Per step it publishes /clock, every robot's `Observation` (only what that robot can sense),
the `WorldState` and Foxglove markers, then waits for the robots' `RobotCommand`s for this
step (lockstep, the default) or for the next tick (fixed-rate real time), steps the core and
publishes an `EpisodeResult` when an episode ends.  It runs `episodes` episodes back to back
and then reports itself finished.

The node is thin: parameters, publish/subscribe, and calls into `sim_node.env`; all numbers
come from the same core that training and `hrmr eval` use, so a ROS run of episode k with
seed S is exactly episode k of `hrmr eval --seed S`.  This module is the only part of
`sim_node` that imports rclpy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from hrmr_msgs.msg import (
    EpisodeResult,
    Observation,
    PolicyUpdate,
    RobotCommand,
    RobotState,
    WorldState,
)
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg

from hrmr_msgs_py import topics
from hrmr_msgs_py.auth import Authenticator
from hrmr_msgs_py.convert import MessageError, from_msg, stamp_ns_from_seconds, to_msg
from hrmr_msgs_py.qos import CLOCK_QOS, CONTROL_QOS, POLICY_QOS, RESULT_QOS, STATE_QOS
from hrmr_msgs_py.throttle import ThrottledWarnings
from sim_node.config import ConfigError, ScenarioConfig
from sim_node.env import BatchedNavEnv
from sim_node.markers import world_markers

LAUNCHER = ["launcher"]  # who checks world states and results live (bag verify: any tag)

OUTCOME_CODES = {
    "success": EpisodeResult.OUTCOME_SUCCESS,
    "collision": EpisodeResult.OUTCOME_COLLISION,
    "timeout": EpisodeResult.OUTCOME_TIMEOUT,
}

# name -> (default, description); the defaults' types are the parameters' types.
PARAMETERS: dict[str, tuple[object, str]] = {
    "scenario": ("square_crossing", "built-in scenario the configuration starts from"),
    "scenario_file": ("", "YAML file of scenario parameters (applied after `scenario`)"),
    "scenario_overrides": ("{}", "JSON mapping of scenario parameters applied last (`hrmr "
                                 "launch --set`)"),
    "robots": (-1, "number of robots N (-1: the scenario's)"),
    "obstacles": (-1, "number of moving obstacles M (-1: the scenario's)"),
    "static_obstacles": (-1, "number of static obstacles S (-1: the scenario's)"),
    "seed": (0, "evaluation seed: episode k is episode k of `hrmr eval --seed`"),
    "first_episode": (0, "id of the first episode to run"),
    "episodes": (1, "episodes to run back to back before finishing"),
    "mode": ("lockstep", "`lockstep` (advance when all commands are in) or `realtime`"),
    "step_deadline": (2.0, "lockstep: wall seconds to wait for commands before holding robots"),
    "rate": (4.0, "realtime: steps per wall second"),
    "startup_timeout": (30.0, "wall seconds to wait for every robot node before starting"),
    "group": (-1, "simulator group k (topics under /env_<k>), -1 for none"),
    "wait_for_recorder": (False, "start only once a recorder subscribes to every topic"),
    "result_readers": (0, "start only once this many nodes read the episode results"),
    "clock_readers": (0, "start only once this many nodes read /clock (a viewer or a probe "
                         "started before the launch, so that it sees every step)"),
    "train": (False, "training: after a robot's last step of an episode, send it a terminal "
                     "observation that carries that step's reward (closes its transition)"),
    "keyring": ("", "the run's keyring folder (messages signed and checked); empty: insecure"),
    "run_id": (0, "the launch's id in every Auth block (0: the keyring's own run id)"),
    "steps_per_version": (0, "training: after this many steps under one policy version, wait "
                             "for the trainer's next PolicyUpdate before the next step (0: "
                             "never wait); keeps the groups from outrunning the trainer"),
    "version_wait_timeout": (10.0, "training: wall seconds to wait for a PolicyUpdate before "
                                   "stepping on anyway: a trainer that stalled or died, or the "
                                   "other groups done, so that this group's share cannot fill "
                                   "an update (a paced update takes ~1-3 s here)"),
}


RECORDER_SETTLE_S = 0.5
"""how long a recorded run waits, once the graph shows every reader, before its first step"""


@dataclass
class SimulatorStats:
    """What the node counted; the launcher prints it at the end."""

    steps: int = 0
    commands_used: int = 0
    commands_dropped: dict[str, int] = field(default_factory=dict)
    robots_held: int = 0
    waits_for_trainer: int = 0
    waited_for_trainer_s: float = 0.0
    step_wall_s: list[float] = field(default_factory=list)
    run_started: float | None = None  # time.monotonic() of the first step's observations
    run_finished: float | None = None  # time.monotonic() when the last episode ended

    def drop(self, why: str) -> None:
        self.commands_dropped[why] = self.commands_dropped.get(why, 0) + 1


class SimulatorNode(Node):
    def __init__(self, parameter_overrides: list[Parameter] | None = None, context=None):
        super().__init__("simulator", parameter_overrides=parameter_overrides or [],
                         context=context)
        for name, (default, description) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=True))  # read once, at start
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        self.config = scenario_from_parameters(p)
        if p["mode"] not in ("lockstep", "realtime"):
            raise ConfigError(f"mode: expected 'lockstep' or 'realtime', got {p['mode']!r}")
        for name in ("episodes", "step_deadline", "rate", "startup_timeout"):
            if not p[name] > 0:
                raise ConfigError(f"{name}: must be > 0, got {p[name]}")
        for name in ("result_readers", "clock_readers", "steps_per_version"):
            if p[name] < 0:
                raise ConfigError(f"{name}: must be >= 0, got {p[name]}")
        self.params = p
        group = None if p["group"] < 0 else p["group"]
        self._group = group
        self.env = BatchedNavEnv(self.config, num_envs=1, seed=p["seed"], auto_reset=False)
        n = self.config.num_robots
        self.wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.auth = Authenticator.for_node(str(p["keyring"]), "simulator",
                                           int(p["run_id"]))
        self.pub_clock = self.create_publisher(ClockMsg, topics.CLOCK, CLOCK_QOS)
        self.pub_world = self.create_publisher(
            WorldState, topics.group_topic(topics.WORLD_STATE, group), STATE_QOS
        )
        self.pub_markers = self._marker_publisher(group)
        self._standard_publishers(group, n)
        self.pub_result = self.create_publisher(
            EpisodeResult, topics.group_topic(topics.EPISODE_RESULT, group), RESULT_QOS
        )
        self.pub_obs = [
            self.create_publisher(
                Observation, topics.robot_topic(i, topics.OBSERVATION, group), CONTROL_QOS
            )
            for i in range(n)
        ]
        self.subs = [
            self.auth.subscribe(
                self, RobotCommand, topics.robot_topic(i, topics.COMMAND, group),
                lambda msg, i=i: self._on_command(i, msg), CONTROL_QOS,
            )
            for i in range(n)
        ]
        self.stats = SimulatorStats()
        self._warn = ThrottledWarnings(self.get_logger().warning)
        self.results: list[dict] = []
        self.frames: list[dict] = []  # world states of the current episode (for plots)
        self.episode_frames: list[list[dict]] = []
        self.finished = False
        self._phase = "starting"
        self._started_at = time.monotonic()
        self._connected_since: float | None = None
        self._episode_index = 0
        self._clock_offset_ns = 0  # sim time at which the current episode started
        self._expected: set[int] = set()
        self._commands: dict[int, tuple[float, float, int]] = {}
        self._outcome: dict | None = None  # reward/done of the last step, for the observations
        self._step_started = 0.0
        self._version = -1  # the newest policy version the trainer announced
        self._steps_this_version = 0
        self._waiting_since: float | None = None  # paced: waiting for the next version
        if p["train"] and int(p["steps_per_version"]) > 0:
            if p["mode"] != "lockstep":
                raise ConfigError("steps_per_version: pacing needs mode lockstep (a real-time "
                                  "simulator steps on its clock), set it to 0")
            if not p["version_wait_timeout"] > 0:
                raise ConfigError("version_wait_timeout: must be > 0, got "
                                  f"{p['version_wait_timeout']}")
            self.auth.subscribe(self, PolicyUpdate, topics.POLICY_UPDATE,
                                self._on_policy_update, POLICY_QOS)
            self.create_timer(1.0, self._check_wait, clock=self.wall)
        # Event-driven: commands advance the step; timers only for start-up and deadlines.
        self._startup_timer = self.create_timer(0.05, self._try_start, clock=self.wall)
        period = (float(p["step_deadline"]) if p["mode"] == "lockstep"
                  else 1.0 / float(p["rate"]))
        self._step_timer = self.create_timer(period, self._on_step_timer, clock=self.wall)
        self._step_timer.cancel()
        self.get_logger().info(
            f"{self.config.scenario}: {n} robots, {self.config.n_obstacles} moving and "
            f"{self.config.num_static_obstacles} static obstacles, {p['episodes']} episode(s) "
            f"from #{p['first_episode']} of seed {p['seed']}, {p['mode']}"
        )

    def _standard_publishers(self, group, n: int) -> None:
        from geometry_msgs.msg import PoseArray
        from nav_msgs.msg import Odometry

        self.pub_odom = [self.create_publisher(
            Odometry, topics.robot_topic(i, topics.ODOM, group), STATE_QOS) for i in range(n)]
        self.pub_obstacles = self.create_publisher(
            PoseArray, topics.group_topic(topics.OBSTACLES, group), STATE_QOS)

    def _publish_standard(self, frame: dict, stamp_ns: int) -> None:
        """Odometry and obstacle poses, built only when somebody listens."""
        from sim_node.standard_topics import obstacle_poses, robot_odometry

        if any(p.get_subscription_count() for p in self.pub_odom):
            for pub, msg in zip(self.pub_odom, robot_odometry(frame, stamp_ns), strict=True):
                pub.publish(msg)
        if self.pub_obstacles.get_subscription_count():
            self.pub_obstacles.publish(obstacle_poses(frame, stamp_ns))

    def _marker_publisher(self, group):
        from visualization_msgs.msg import MarkerArray

        return self.create_publisher(
            MarkerArray, topics.group_topic(topics.MARKERS, group), STATE_QOS
        )

    # ---- protocol ----------------------------------------------------------------------------
    def _try_start(self) -> None:
        now = time.monotonic()
        waited = now - self._started_at
        connected = self._robots_connected()
        if connected and self.params["wait_for_recorder"]:
            # The graph shows the recorder subscribed before every robot's own writers have
            # matched it.  Robots hold their first command until its writer has matched the
            # recorder (`command_readers`); their radio writers get this moment to match too.
            self._connected_since = self._connected_since or now
            connected = now - self._connected_since >= RECORDER_SETTLE_S
        elif not connected:
            self._connected_since = None
        if connected or waited > float(self.params["startup_timeout"]):
            if not connected:
                self.get_logger().warning("starting without every robot node connected")
            self._startup_timer.cancel()
            self._start_episode()

    def _on_step_timer(self) -> None:
        """Lockstep: the deadline passed with commands missing.  Realtime: the next tick."""
        if self._phase == "running":
            self._advance()

    def _robots_connected(self) -> bool:
        readers = 2 if self.params["wait_for_recorder"] else 1  # the robot (+ the recorder)
        recorded = not self.params["wait_for_recorder"] or all(
            p.get_subscription_count() > 0 for p in (self.pub_world, self.pub_markers,
                                                     self.pub_clock))
        results_read = self.pub_result.get_subscription_count() >= int(
            self.params["result_readers"])
        clock_read = self.pub_clock.get_subscription_count() >= int(self.params["clock_readers"])
        observed = all(p.get_subscription_count() >= readers for p in self.pub_obs)
        commanded = all(self.count_publishers(s.topic_name) > 0 for s in self.subs)
        if self.params["wait_for_recorder"]:  # the recorder also reads what robots publish
            commanded = commanded and all(
                self.count_subscribers(s.topic_name) >= 2 for s in self.subs)
            comm = topics.group_topic(topics.COMM, self._group)
            recorded = recorded and self.count_subscribers(comm) >= len(self.subs) + 1
        return recorded and results_read and clock_read and observed and commanded

    def _start_episode(self) -> None:
        episode_id = int(self.params["first_episode"]) + self._episode_index
        self.env.reset(episode_ids=np.array([episode_id]))
        self.frames = []
        self._phase = "running"
        if self.stats.run_started is None:
            self.stats.run_started = time.monotonic()
        self._outcome = None
        self._expected = set()
        self._publish_step()

    def _on_command(self, robot: int, msg: RobotCommand) -> None:
        refused = self.auth.check(msg, f"robot_{robot}", f"command {robot}")
        if refused is not None:  # forged, replayed, another run's, or another robot's
            self.stats.drop(f"unauthenticated ({refused})")
            self._warn.warn(refused, f"dropped a command on robot_{robot}'s topic: {refused}")
            return
        try:
            data = from_msg(msg)
        except MessageError as err:
            self.stats.drop("malformed")
            self._warn.warn("malformed command", f"dropped a command on robot_{robot}'s topic: "
                            f"{err}")
            return
        if data["robot_id"] != robot:
            self.stats.drop("wrong robot")
            return
        if self._phase != "running" or (data["episode"], data["step"]) != self._current_key():
            self.stats.drop("wrong step")
            return
        if robot not in self._expected:
            self.stats.drop("not expected")
            return
        self._commands[robot] = (data["speed"], data["heading_change"], data["target_index"])
        if self.params["mode"] == "lockstep" and self._expected <= set(self._commands):
            self._advance()

    def _current_key(self) -> tuple[int, int]:
        return int(self.env.episode_id[0]), int(self.env.t[0])

    def _advance(self) -> None:
        self._step_timer.cancel()
        n = self.config.num_robots
        speed, turn = np.zeros((1, n)), np.zeros((1, n))
        target = self.env.selected.copy()
        missing = sorted(self._expected - set(self._commands))
        if missing:
            self.stats.robots_held += len(missing)
            self._warn.warn(
                "held", f"episode {self._current_key()[0]} step {self._current_key()[1]}: no "
                f"command from robot(s) {missing} in time; holding them still")
        for robot, (v, w, k) in self._commands.items():
            if not 0 <= k < self.config.n_targets:
                self.stats.drop("bad target")
                continue
            speed[0, robot], turn[0, robot], target[0, robot] = v, w, k
            self.stats.commands_used += 1
        self.stats.step_wall_s.append(time.monotonic() - self._step_started)
        result = self.env.step(speed, turn, target)
        self.stats.steps += 1
        self._outcome = {"reward": result.reward[0], "done": result.robot_done[0],
                         "truncated": bool(result.truncated[0])}
        if self.stats.steps % 20 == 0:
            walls = self.stats.step_wall_s[-20:]
            self.get_logger().debug(f"step wall time mean {1e3 * np.mean(walls):.1f} ms")
        if result.episode_done[0]:
            final = self._frame()
            self.frames.append(final)
            episode, step = self._current_key()
            stamp_ns = self._stamp(float(final["time"]))
            self.pub_world.publish(self.auth.sign(to_msg(WorldState, world_state_data(
                final, self.config, episode, step, stamp_ns)), LAUNCHER))
            self._publish_standard(final, stamp_ns)
            if self.params["train"]:
                self._publish_terminal(sorted(self._expected))
            self._finish_episode(result)
        else:
            self._publish_step()

    def _finish_episode(self, result) -> None:
        record = result.records()[0]
        self.results.append(record)
        self.episode_frames.append(self.frames)
        arrival = np.nan_to_num(result.arrival_time[0], nan=-1.0)
        extra = result.extra_time[0]
        msg = to_msg(EpisodeResult, {
            "stamp_ns": self._stamp(float(self.env.t[0] * self.config.dt)),
            "episode": record["episode_id"],
            "outcome": OUTCOME_CODES[record["outcome"]],
            "steps": record["steps"],
            "robot_ids": np.arange(self.config.num_robots),
            "arrival_times": arrival,
            "extra_time": -1.0 if np.isnan(extra) else float(extra),
            "mean_reward": record["episode_reward"],
        })
        self.pub_result.publish(self.auth.sign(msg, LAUNCHER))
        # the next episode's time 0 is one step after this one's end: /clock never goes back
        self._clock_offset_ns += stamp_ns_from_seconds((float(self.env.t[0]) + 1) * self.config.dt)
        self.get_logger().info(
            f"episode {record['episode_id']}: {record['outcome']} after {record['steps']} steps"
        )
        self._episode_index += 1
        if self._episode_index >= int(self.params["episodes"]):
            self.finished = True
            self.stats.run_finished = time.monotonic()
            self._phase = "finished"
        else:
            self._start_episode()

    # ---- publishing --------------------------------------------------------------------------
    def _stamp(self, episode_time_s: float) -> int:
        """The run's sim time in ns of a moment of the current episode: the episodes follow
        each other on one monotonic timeline (/clock, every stamp), as ROS tools expect."""
        return self._clock_offset_ns + stamp_ns_from_seconds(episode_time_s)

    def _frame(self) -> dict:
        world = self.env.world_state()
        return {key: np.asarray(value)[0] if np.ndim(value) else value
                for key, value in world.items()}

    def _publish_step(self) -> None:
        if self._waiting_since is None and 0 < int(self.params["steps_per_version"]) <= (
                self._steps_this_version):
            self._waiting_since = time.monotonic()  # _on_policy_update publishes this step
            self.stats.waits_for_trainer += 1
            return
        self._steps_this_version += 1
        frame = self._frame()
        self.frames.append(frame)
        stamp_ns = self._stamp(float(frame["time"]))
        clock = ClockMsg()
        clock.clock.sec, clock.clock.nanosec = divmod(stamp_ns, 1_000_000_000)
        self.pub_clock.publish(clock)
        episode, step = self._current_key()
        self.pub_world.publish(self.auth.sign(
            to_msg(WorldState, world_state_data(frame, self.config, episode, step, stamp_ns)),
            LAUNCHER))
        if self.pub_markers.get_subscription_count():  # ~100 Marker objects: only for a reader
            self.pub_markers.publish(world_markers(frame, self.config, stamp_ns))
        self._publish_standard(frame, stamp_ns)
        observations = observation_data(frame, self.config, episode, step, stamp_ns,
                                        self._outcome)
        if self.params["train"]:  # robots that left the arena (collided) get a terminal one
            self._publish_terminal(sorted(self._expected - set(observations)), frame)
        self._expected = set(observations)
        self._commands = {}
        for robot, data in observations.items():
            self.pub_obs[robot].publish(self.auth.sign(to_msg(Observation, data),
                                                       [f"robot_{robot}"]))
        self._step_started = time.monotonic()
        self._step_timer.reset()

    def _on_policy_update(self, msg) -> None:
        """Paced training: a new version opens the next `steps_per_version` steps."""
        if self.auth.check(msg, "trainer", "policy update") is not None:
            self.stats.drop("unauthenticated policy update")
            return
        if int(msg.version) <= self._version:
            return
        self._version = int(msg.version)
        self._steps_this_version = 0
        self._resume()

    def _check_wait(self) -> None:
        if self._waiting_since is not None and time.monotonic() - self._waiting_since > float(
                self.params["version_wait_timeout"]):
            self._warn.warn("no version", f"no PolicyUpdate for "
                            f"{self.params['version_wait_timeout']} s; stepping on")
            self._steps_this_version = 0
            self._resume()

    def _resume(self) -> None:
        if self._waiting_since is None:
            return
        self.stats.waited_for_trainer_s += time.monotonic() - self._waiting_since
        self._waiting_since = None
        if self._phase == "running":
            self._publish_step()

    def _publish_terminal(self, robots: list[int], frame: dict | None = None) -> None:
        """Training: the observation after a robot's last step of the episode, flagged terminal
        (no command wanted); it carries that step's reward and done flags."""
        if not robots:
            return
        frame = frame if frame is not None else self.frames[-1]
        episode, step = self._current_key()
        stamp_ns = self._stamp(float(frame["time"]))
        observations = observation_data(frame, self.config, episode, step, stamp_ns,
                                        self._outcome, robots=robots)
        for robot, data in observations.items():
            self.pub_obs[robot].publish(self.auth.sign(to_msg(Observation, data),
                                                       [f"robot_{robot}"]))


def scenario_from_parameters(p: dict) -> ScenarioConfig:
    """The validated scenario of the node's parameters: built-in, then file, then counts,
    then `scenario_overrides`, merged first and validated once (a count may be what makes the
    file's values fit)."""
    import json

    import yaml

    from sim_node.config import merge_overrides

    data: dict = {}
    if p["scenario_file"]:
        try:
            loaded = yaml.safe_load(Path(p["scenario_file"]).read_text()) or {}
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"scenario_file: cannot read {p['scenario_file']}: {err}") from err
        if not isinstance(loaded, dict):
            raise ConfigError(f"scenario_file: {p['scenario_file']} is not a mapping")
        data.update(loaded)
    for param, key in (("robots", "num_robots"), ("obstacles", "num_obstacles"),
                       ("static_obstacles", "num_static_obstacles")):
        if p[param] >= 0:
            data[key] = p[param]
    try:
        overrides = json.loads(p.get("scenario_overrides") or "{}")
    except json.JSONDecodeError as err:
        raise ConfigError(f"scenario_overrides: not JSON ({err.msg})") from None
    if not isinstance(overrides, dict):
        raise ConfigError("scenario_overrides: expected a JSON mapping")
    merge_overrides(data, overrides)
    return ScenarioConfig.from_dict(data, base=ScenarioConfig.builtin(p["scenario"]))


def _status(frame: dict) -> np.ndarray:
    return np.where(
        frame["robot_collided"], RobotState.STATUS_COLLIDED,
        np.where(frame["robot_arrived"], RobotState.STATUS_ARRIVED, RobotState.STATUS_ACTIVE),
    ).astype(np.uint8)


def _robot_state_matrix(frame: dict) -> np.ndarray:
    return np.column_stack([
        frame["robot_pos"], frame["robot_vel"], frame["robot_theta"], frame["robot_radius"],
    ])


def world_state_data(
    frame: dict, config: ScenarioConfig, episode: int, step: int, stamp_ns: int
) -> dict:
    """WorldState plain data of one env's world-state frame."""
    n_moving = int(frame["num_moving_obstacles"])
    n_obstacles = len(frame["obstacle_radius"])
    return {
        "stamp_ns": stamp_ns,
        "episode": episode,
        "step": step,
        "arena_size": config.arena_size,
        "dt": config.dt,
        "robot_ids": np.arange(len(frame["robot_pos"])),
        "robot_states": _robot_state_matrix(frame),
        "robot_claimed_target": frame["robot_claim"],
        "robot_status": _status(frame),
        "obstacle_ids": np.arange(n_obstacles),
        "obstacle_states": np.column_stack(
            [frame["obstacle_pos"], frame["obstacle_vel"], frame["obstacle_radius"]]
        ),
        "obstacle_static": np.arange(n_obstacles) >= n_moving,
        "target_positions": frame["targets"],
        "target_claimed_by": frame["target_claimed_by"],
    }


def observation_data(
    frame: dict, config: ScenarioConfig, episode: int, step: int, stamp_ns: int,
    outcome: dict | None = None, robots: list[int] | None = None,
) -> dict[int, dict]:
    """Observation plain data for every robot still in the arena (active or parked).

    `outcome` (reward, done (N,), truncated) of the step that led here fills the training
    fields (zeros when None: the first step).  `robots` given: terminal observations for
    those robots instead (present or not), whose `present_ids` are those robots.

    A robot sees the robots still in the arena and the obstacles within the detection range
    (centre distance <= d_d, as the core's `build_local_observation`), every target, and the
    ids of the robots within communication range (its radio's neighbour table).
    """
    states = _robot_state_matrix(frame)
    status = _status(frame)
    pos = frame["robot_pos"]
    # In the arena: every robot that has not collided (at the episode's end that includes
    # those the step limit cut off, as the core's final observation has them), less parked
    # robots when `parked_robots: removed` takes them out.
    present = ~np.asarray(frame["robot_collided"], dtype=bool)
    if config.parked_robots == "removed":
        present &= ~np.asarray(frame["robot_arrived"], dtype=bool)
    d_rr = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
    d_ro = np.linalg.norm(pos[:, None, :] - frame["obstacle_pos"][None, :, :], axis=-1)
    obstacle_states = np.column_stack(
        [frame["obstacle_pos"], frame["obstacle_vel"], frame["obstacle_radius"]]
    )
    out: dict[int, dict] = {}
    ids = np.arange(len(pos))
    n = len(pos)
    reward = np.zeros(n) if outcome is None else np.asarray(outcome["reward"], dtype=np.float64)
    done = np.zeros(n, bool) if outcome is None else np.asarray(outcome["done"], dtype=bool)
    truncated = False if outcome is None else bool(outcome["truncated"])
    receivers = np.flatnonzero(present) if robots is None else np.asarray(robots, dtype=int)
    for i in receivers:
        others = present & (ids != i)
        seen = others & (d_rr[i] <= config.detection_range)
        seen_obstacles = d_ro[i] <= config.detection_range
        out[int(i)] = {
            "stamp_ns": stamp_ns,
            "episode": episode,
            "step": step,
            "step_limit": config.max_steps,
            "v_pref": config.v_pref,
            "max_turn": config.max_turn,
            "ego": {
                "stamp_ns": stamp_ns, "id": int(i), "position": pos[i],
                "velocity": frame["robot_vel"][i], "heading": float(frame["robot_theta"][i]),
                "radius": float(frame["robot_radius"][i]),
                "claimed_target": int(frame["robot_claim"][i]), "status": int(status[i]),
            },
            "robot_ids": ids[seen],
            "robot_states": states[seen],
            "robot_status": status[seen],
            "robot_intents": frame["robot_intent"][seen],
            "obstacle_ids": np.flatnonzero(seen_obstacles),
            "obstacle_states": obstacle_states[seen_obstacles],
            "target_positions": frame["targets"],
            "target_claimed_by": frame["target_claimed_by"],
            "comm_neighbor_ids": ids[others & (d_rr[i] <= config.comm_range)],
            "reward": float(reward[i]),
            "done": bool(done[i]),
            "truncated": truncated,
            "terminal": robots is not None,
            "present_ids": receivers,
        }
    return out
