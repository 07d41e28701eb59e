"""The robot node: one robot's decision per step, from its own observation and its neighbours'
messages only (namespace /robot_<i>).

Per step (see docs/architecture.md):
  Observation -> local encoding (h_hat, Q/K/V) -> for each of K hops: publish CommMessage,
  gather the messages of the robots in its radio neighbour table for the same episode/step/
  hop until all are in or `hop_deadline` passes, update -> act -> RobotCommand.

Everything is callback-driven (no blocking waits), so any number of robot nodes can share one
executor in one process.  Messages for a later step or hop are kept until their turn; stale,
malformed, non-finite, out-of-range or unexpected ones are dropped and counted by reason.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from hrmr_msgs.msg import CommMessage, Observation, RobotCommand, RobotState
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter

from hrmr_msgs_py import topics
from hrmr_msgs_py.auth import Authenticator
from hrmr_msgs_py.convert import MessageError, from_msg, to_msg
from hrmr_msgs_py.peek import comm_routing
from hrmr_msgs_py.qos import COMM_QOS, CONTROL_QOS
from policies.config import UNTIL_CHOICES, recipe_speed_entropy_weight
from policies.controller import load_model
from policies.meppo import objective_entropy
from policies.model import (
    RobotState as PolicyState,
)
from policies.model import (
    TorchObs,
    act,
    communication_hop,
    local_encoding,
    to_env_action,
)
from policies.safety_filter import (
    MAX_HORIZON,
    ROBOT_CHOICES,
    Kinematics,
    filter_observed_command,
)
from sim_node.observation import build_local_observation

SIMULATOR, TRAINER = ["simulator"], ["trainer"]  # the receivers of commands, transitions

PARAMETERS: dict[str, tuple[object, str]] = {
    "robot_id": (0, "this robot's index i (namespace /robot_<i>)"),
    "policy": ("", "policy checkpoint (.pt) written by `hrmr train`"),
    "deterministic": (True, "act with the Gaussian's mean and the most likely target"),
    "hop_deadline": (0.5, "wall seconds to wait for the neighbours' messages of one hop"),
    "resend_after": (0.2, "wall seconds a hop waits before the robot sends its message again, "
                          "and again each time as long; a neighbour already past that hop answers "
                          "with its own (radio is best effort); 0: never"),
    "comm_range": (1.5, "radio range [m]: messages from farther senders are dropped"),
    "group": (-1, "simulator group k (topics under /env_<k>), -1 for none"),
    "command_readers": (1, "the first command waits (up to 1 s) until this many readers have "
                           "matched the command writer: the simulator, + a recorder"),
    "seed": (0, "seed of the action sampler (stochastic mode)"),
    "future_steps_kept": (2, "how many steps ahead early messages are kept for"),
    "train": (False, "training mode: sample actions, publish Transitions, load PolicyUpdates"),
    "policy_version": (-1, "version of the initial policy (-1: the checkpoint's update count)"),
    "speed_entropy_weight": (-1.0, "training: weight of the speed component in the entropy a "
                                   "Transition reports for MEPPO's reward bonus (-1: the "
                                   "checkpoint's meppo_config, else 1)"),
    "keyring": ("", "the run's keyring folder (messages signed and checked); empty: insecure"),
    "run_id": (0, "the launch's id in every Auth block (0: the keyring's own run id)"),
    "safety_filter": (0, "steps (1-32) policies.safety_filter looks ahead on each command: "
                         "one whose straight line meets an observed obstacle (or robot, see "
                         "filter_robots) is replaced by a safer one (0: off; not in training)"),
    "filter_robots": ("none", "robots the safety filter avoids too: none, parked, all"),
    "filter_until": ("horizon", "the safety filter's lines: over the whole look-ahead "
                                "(horizon), or until they bring the robot onto a free target "
                                "(arrival; needs goal_distance)"),
    "step_dt": (0.0, "the simulator's step [s], which the safety filter's straight lines "
                     "need (the launcher sets it)"),
    "goal_distance": (0.0, "the scenario's d_min [m]: a robot this close to a free target is "
                           "parked there (filter_until arrival; the launcher sets it)"),
    "update_dir": ("", "training: file:// policy updates are read only from under this folder "
                       "(the trainer's output folder; empty: any folder)"),
}
COMMAND_MATCH_WAIT_S = 1.0
"""how long the first command may wait for its readers (the simulator's step deadline is
longer): the graph can show a recorder before this robot's writer has matched it, and a command
sent before then is missing from the bag"""
MAX_UPDATE_BYTES = 256 * 1024 * 1024
"""a file:// policy update larger than this is refused (a checkpoint is a few MB)"""
MAX_INBOX_KEYS = 16
"""(episode, step, hop) slots of early messages kept at least this many, and as many as the
look-ahead window needs (about (future_steps_kept + 2) x hops x 2 episodes); this also bounds
the inbox before the robot's first observation"""
MAX_SENDERS_PER_KEY = 64
"""senders kept per slot (a robot hears at most its N - 1 neighbours): a flood of invented
sender ids cannot grow memory without bound (slots x senders x ~2 KB stays a few MB)"""
EPISODES_AHEAD = 1
"""an observation more than this many episodes ahead of the current one is dropped: one
message with a far-future episode must not make the robot ignore every real one after it"""
_RANGE_SLACK = 1e-9  # m: the simulator's own `<= comm_range` test, with float rounding


@dataclass
class RobotNodeStats:
    steps: int = 0
    messages_used: int = 0
    messages_missing: int = 0
    messages_resent: int = 0
    """own messages sent again: while a hop waited, or answering a neighbour still at it"""
    commands_filtered: int = 0
    """commands the safety filter replaced"""
    dropped: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    decision_wall_s: list[float] = field(default_factory=list)


class RobotNode(Node):
    def __init__(self, robot_id: int | None = None,
                 parameter_overrides: list[Parameter] | None = None, model=None, context=None):
        # In its own process the launcher puts the node in /robot_<i> with `-r __ns:=...`; in a
        # shared process the namespace comes from `robot_id` here.
        overrides = list(parameter_overrides or [])
        namespace = None
        if robot_id is not None:
            overrides.append(Parameter("robot_id", value=int(robot_id)))
            group = _override(overrides, "group", -1)
            namespace = topics.robot_namespace(robot_id, None if group < 0 else group)
        super().__init__("robot", namespace=namespace, parameter_overrides=overrides,
                         context=context)
        for name, (default, description) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=True))  # read once, at start
        self.robot_id = int(self.get_parameter("robot_id").value)
        if self.robot_id < 0:
            raise ValueError(f"robot_id: must be >= 0, got {self.robot_id}")
        self.deterministic = bool(self.get_parameter("deterministic").value)
        self.hop_deadline = float(self.get_parameter("hop_deadline").value)
        self.resend_after = float(self.get_parameter("resend_after").value)
        self.command_readers = int(self.get_parameter("command_readers").value)
        if self.command_readers < 0:
            raise ValueError(f"command_readers must be >= 0, got {self.command_readers}")
        if not (self.hop_deadline > 0 and self.resend_after >= 0):
            raise ValueError(f"hop_deadline must be > 0 and resend_after >= 0, got "
                             f"{self.hop_deadline} and {self.resend_after}")
        self.comm_range = float(self.get_parameter("comm_range").value)
        self.future_steps = int(self.get_parameter("future_steps_kept").value)
        self._read_safety_filter()
        checkpoint = None
        if model is None:
            policy = str(self.get_parameter("policy").value)
            if not policy:
                raise ValueError("policy: a checkpoint path is required")
            model, checkpoint = load_model(policy)
        self.model = model.eval()
        self.hops = int(self.model.config.hops)
        self.max_inbox_keys = max(MAX_INBOX_KEYS, 2 * (self.future_steps + 2) * max(self.hops, 1))
        self.auth = Authenticator.for_node(str(self.get_parameter("keyring").value),
                                           f"robot_{self.robot_id}",
                                           int(self.get_parameter("run_id").value))
        self._warm_up()
        self.dim = int(self.model.config.hidden)
        self.generator = torch.Generator().manual_seed(
            int(self.get_parameter("seed").value) * 1000 + self.robot_id
        )
        group_index = int(self.get_parameter("group").value)
        group_arg = None if group_index < 0 else group_index
        self.pub_comm = self.create_publisher(
            CommMessage, topics.group_topic(topics.COMM, group_arg), COMM_QOS
        )
        self.pub_command = self.create_publisher(
            RobotCommand, topics.robot_topic(self.robot_id, topics.COMMAND, group_arg),
            CONTROL_QOS,
        )
        self.auth.subscribe(
            self, Observation, topics.robot_topic(self.robot_id, topics.OBSERVATION, group_arg),
            self._on_observation, CONTROL_QOS,
        )
        self.auth.subscribe(  # raw: most of the channel is dropped before deserialising
            self, CommMessage, topics.group_topic(topics.COMM, group_arg), self._on_comm,
            COMM_QOS, prefilter=self._comm_wanted,
        )
        self.stats = RobotNodeStats()
        self._key: tuple[int, int] | None = None  # (episode, step) being decided
        self._last_target: tuple[int, int] | None = None  # (episode, target) last commanded
        self._own = -1  # the own_intent the decision in progress saw
        self._last_turn: tuple[int, float] | None = None  # (episode, heading change) last sent
        self._own_turn = 0.0  # the last turn [rad] the decision in progress saw
        self._hop = 0
        self._state: PolicyState | None = None
        self._obs: dict | None = None
        self._expected: set[int] = set()
        self._inbox: dict[tuple[int, int, int], dict[int, dict]] = defaultdict(dict)
        self._decision_started = 0.0
        self._waiting = False
        self._hop_timer = self.create_timer(
            self.hop_deadline, self._on_hop_deadline, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )
        self._hop_timer.cancel()
        # A best-effort message lost under load would otherwise cost a whole hop deadline (and
        # the episode would differ from a clean run): a waiting robot repeats its message; a
        # neighbour that already used that hop takes the repeat as a sign that it lost ours.
        self._sent: dict[int, dict] = {}  # hop -> this step's message payload
        self._answered: dict[tuple[int, int], float] = {}  # (hop, sender) -> when answered
        self._resend_timer = self.create_timer(
            max(self.resend_after, 1e-3), self._on_resend,
            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._resend_timer.cancel()
        self._held_command: tuple[object, float] | None = None  # (message, held since)
        self._match_timer = self.create_timer(0.01, self._on_match_poll,
                                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._match_timer.cancel()
        self._commands_matched = False
        self.train = bool(self.get_parameter("train").value)
        if self.train:
            self._init_training(checkpoint, group_arg)

    def _read_safety_filter(self) -> None:
        self.safety_filter = int(self.get_parameter("safety_filter").value)
        self.filter_robots = str(self.get_parameter("filter_robots").value)
        self.step_dt = float(self.get_parameter("step_dt").value)
        self.filter_until = str(self.get_parameter("filter_until").value)
        self.goal_distance = float(self.get_parameter("goal_distance").value)
        if not 0 <= self.safety_filter <= MAX_HORIZON:
            raise ValueError(f"safety_filter must be 0 (off) or 1 to {MAX_HORIZON} steps, got "
                             f"{self.safety_filter}")
        if self.filter_robots not in ROBOT_CHOICES:
            raise ValueError(f"filter_robots must be one of {ROBOT_CHOICES}, got "
                             f"{self.filter_robots!r}")
        if self.safety_filter and not (self.step_dt > 0 and np.isfinite(self.step_dt)):
            raise ValueError(f"safety_filter needs step_dt, the simulator's step [s] > 0, got "
                             f"{self.step_dt}")
        if self.filter_until not in UNTIL_CHOICES:
            raise ValueError(f"filter_until must be one of {UNTIL_CHOICES}, got "
                             f"{self.filter_until!r}")
        if self.safety_filter and self.filter_until == "arrival" and not (
                self.goal_distance > 0 and np.isfinite(self.goal_distance)):
            raise ValueError(f"filter_until arrival needs goal_distance, the scenario's d_min "
                             f"[m] > 0, got {self.goal_distance}")
        if self.safety_filter and bool(self.get_parameter("train").value):
            raise ValueError("safety_filter is not for training: a Transition must carry the "
                             "command the robot sampled")

    # ---- observation -> local encoding -------------------------------------------------------
    def _on_observation(self, msg: Observation) -> None:
        refused = self.auth.check(msg, "simulator", "observation")
        if refused is not None:
            self._drop(f"unauthenticated observation ({refused})")
            return
        try:
            data = from_msg(msg)
        except MessageError as err:
            self._drop("malformed observation", err)
            return
        if data["ego"]["id"] != self.robot_id:
            self._drop("observation for another robot")
            return
        key = (int(data["episode"]), int(data["step"]))
        if self._key is not None and key <= self._key:
            self._drop("stale observation")
            return
        if self._key is not None and key[0] > self._key[0] + EPISODES_AHEAD:
            self._drop("observation too far ahead")
            return
        if key[1] > int(data["step_limit"]):
            self._drop("observation step beyond its limit")
            return
        if (self.train or data["terminal"]) and not self._training_observation(data, key):
            return
        if self._waiting:
            self.get_logger().warning(
                f"new observation {key} before finishing {self._key}: abandoning that step"
            )
        self._decision_started = time.perf_counter()
        self._key, self._hop, self._obs = key, 0, data
        self._sent, self._answered = {}, {}
        self._expected = {int(j) for j in data["comm_neighbor_ids"]} - {self.robot_id}
        self._neighbour_identities = [f"robot_{j}" for j in sorted(self._expected)]
        self._forget_before(key)
        with torch.no_grad():
            self._own = self._own_intent(key[0])
            self._own_turn = self._previous_turn(key[0])
            self._state = local_encoding(self.model, local_observation(
                data, self._own, self._own_turn / float(data["max_turn"])))
        self._start_hop()

    def _own_intent(self, episode: int) -> int:
        """The target this robot's last command of `episode` headed for, -1 before its first:
        what the simulator's env.intent holds for it (the `own_intent` target column)."""
        if self._last_target is None or self._last_target[0] != episode:
            return -1
        return self._last_target[1]

    def _previous_turn(self, episode: int) -> float:
        """The heading change [rad] this robot last sent in `episode`, 0 before its first:
        what the simulator's env.last_turn holds for it (the `last_turn` ego column)."""
        if self._last_turn is None or self._last_turn[0] != episode:
            return 0.0
        return self._last_turn[1]

    def _start_hop(self) -> None:
        if self._hop >= self.hops:
            self._finish()
            return
        q, k, v = self._state.message()
        episode, step = self._key
        self._sent[self._hop] = {
            "stamp_ns": self._obs["stamp_ns"], "sender_id": self.robot_id, "episode": episode,
            "step": step, "hop": self._hop, "sender_position": self._obs["ego"]["position"],
            "query": q.numpy(), "key": k.numpy(), "value": v.numpy(),
        }
        self._publish_comm(self._hop)
        self._waiting = True
        self._hop_timer.reset()
        if self.resend_after > 0:
            self._resend_timer.reset()
        self._check_hop()

    def _publish_comm(self, hop: int) -> None:
        """Signed afresh each time: a repeat has its own sequence number, not a replay's."""
        self.pub_comm.publish(self.auth.sign(to_msg(CommMessage, self._sent[hop]),
                                             self._neighbour_identities))

    def _on_resend(self) -> None:
        if not self._waiting or self._hop not in self._sent:
            self._resend_timer.cancel()
            return
        self._publish_comm(self._hop)
        self.stats.messages_resent += 1

    def _answer_behind(self, sender: int, hop: int) -> None:
        """`sender` is still at `hop` of our step: it lost our message, send it again (at most
        once per resend interval and sender, so a repeating neighbour cannot make us flood)."""
        now = time.monotonic()
        last = self._answered.get((hop, sender))
        if hop not in self._sent or (last is not None and now - last < self.resend_after):
            return
        self._answered[(hop, sender)] = now
        self._publish_comm(hop)
        self.stats.messages_resent += 1

    # ---- communication -----------------------------------------------------------------------
    def _comm_wanted(self, wire: bytes) -> bool:
        """On the raw bytes: False for what the routing fields alone rule out."""
        routing = comm_routing(wire)
        return routing is None or self._early_comm_drop(*routing) is None

    def _early_comm_drop(self, sender: int, episode: int, step: int, hop: int) -> str | None:
        """Why a radio message is of no use, judged on its routing fields (counted), or None.
        With many robots most of the shared channel's traffic ends here."""
        if sender == self.robot_id:
            return "own"  # our own transmission on the shared channel (not counted)
        if self._key is None:
            return None
        reason = None
        if (episode, step) == self._key and sender not in self._expected and 0 <= hop < max(
                self.hops, 1):
            reason = "stale message" if hop < self._hop else "sender not a neighbour"
        elif (episode, step) < self._key:
            reason = "stale message"
        elif self._too_far_ahead((episode, step, hop)):
            reason = "message too far ahead"  # a flood costs little
        if reason is not None:
            self._drop(reason)
        return reason

    def _on_comm(self, msg: CommMessage) -> None:
        if self._early_comm_drop(msg.sender_id, msg.episode, msg.step, msg.hop) is not None:
            return
        refused = self.auth.check(msg, f"robot_{msg.sender_id}", "comm")
        if refused is not None:  # e.g. one robot's key forging another robot's sender_id
            self._drop(f"unauthenticated message ({refused})")
            return
        try:
            data = from_msg(msg)
        except MessageError as err:
            self._drop("malformed message", err)
            return
        if len(data["query"]) != self.dim:
            self._drop("wrong embedding size")
            return
        key = (int(data["episode"]), int(data["step"]), int(data["hop"]))
        if data["hop"] >= max(self.hops, 1):
            self._drop("hop out of range")
            return
        if self._key is not None:
            if key[:2] == self._key and key[2] < self._hop and self.resend_after > 0 and (
                    int(data["sender_id"]) in self._expected):
                self._answer_behind(int(data["sender_id"]), key[2])  # not junk: not counted
                return
            if key[:2] < self._key or (key[:2] == self._key and key[2] < self._hop):
                self._drop("stale message")
                return
            if self._too_far_ahead(key):
                self._drop("message too far ahead")
                return
        box = self._inbox.get(key)
        if box is None and len(self._inbox) >= self.max_inbox_keys:
            farthest = max(self._inbox)
            if farthest < key:
                self._drop("inbox full")
                return
            del self._inbox[farthest]  # a nearer slot is worth more than the farthest one
            self.stats.dropped["inbox full"] += 1
        sender = int(data["sender_id"])
        if box is not None and sender not in box and len(box) >= MAX_SENDERS_PER_KEY:
            self._drop("inbox full")
            return
        self._inbox[key][sender] = data
        if self._waiting and key == (*self._key, self._hop):
            self._check_hop()

    def _on_hop_deadline(self) -> None:
        self._check_hop(timed_out=True)

    def _check_hop(self, timed_out: bool = False) -> None:
        if not self._waiting:
            return
        box = self._inbox.get((*self._key, self._hop), {})
        if not (timed_out or self._expected <= set(box)):
            return
        self._hop_timer.cancel()
        self._resend_timer.cancel()
        self._waiting = False
        usable = self._usable(box)
        missing = self._expected - set(usable)
        self.stats.messages_missing += len(missing)
        self.stats.messages_used += len(usable)
        senders = sorted(usable)  # the batched model's neighbour order
        if senders:
            qkv = tuple(
                torch.from_numpy(np.stack([usable[j][name] for j in senders]))
                for name in ("query", "key", "value")
            )
        else:
            empty = torch.zeros((0, self.dim))
            qkv = (empty, empty, empty)
        with torch.no_grad():
            self._state = communication_hop(self.model, self._state, qkv)
        self._inbox.pop((*self._key, self._hop), None)
        self._hop += 1
        self._start_hop()

    def _usable(self, box: dict[int, dict]) -> dict[int, dict]:
        """The messages of this hop from robots in the neighbour table and in radio range."""
        own = np.asarray(self._obs["ego"]["position"])
        usable = {}
        for sender, data in box.items():
            if sender not in self._expected:
                self._drop("sender not a neighbour")
                continue
            if np.linalg.norm(np.asarray(data["sender_position"]) - own) > (
                self.comm_range + _RANGE_SLACK
            ):
                self._drop("sender out of range")
                continue
            usable[sender] = data
        return usable

    # ---- act ---------------------------------------------------------------------------------
    def _finish(self) -> None:
        self._waiting = False
        with torch.no_grad():
            out = act(self.model, self._state, deterministic=self.deterministic,
                      generator=self.generator)
            v_pref = torch.tensor(np.float32(self._obs["v_pref"]))
            speed, turn = to_env_action(out.raw, v_pref, float(self._obs["max_turn"]),
                                        self.model.config.speed_headroom)
        command = float(np.float32(speed.item())), float(np.float32(turn.item()))
        if self.safety_filter:
            command = self._filtered(*command)
        episode, step = self._key
        self._last_target = (episode, int(out.target.item()))
        self._last_turn = (episode, command[1])
        self._send_command(self.auth.sign(to_msg(RobotCommand, {
            "stamp_ns": self._obs["stamp_ns"], "robot_id": self.robot_id, "episode": episode,
            "step": step, "speed": command[0], "heading_change": command[1],
            "target_index": int(out.target.item()),
        }), SIMULATOR))
        self.stats.steps += 1
        self.stats.decision_wall_s.append(time.perf_counter() - self._decision_started)
        if self.train:
            self._remember_action(out, speed, turn)

    def _filtered(self, speed: float, turn: float) -> tuple[float, float]:
        """The command through the safety filter, on what this step's Observation shows (the
        simulator sent only what is within detection range)."""
        data = self._obs
        kin = Kinematics(float(data["ego"]["radius"]), float(data["v_pref"]),
                         float(data["max_turn"]), self.step_dt, np.inf, self.goal_distance)
        status = np.asarray(data["robot_status"])
        targets = None
        if self.filter_until == "arrival":
            targets = (data["target_positions"], np.asarray(data["target_claimed_by"]) < 0)
        speed, turn, replaced = filter_observed_command(
            speed, turn, data["ego"], kin, data["obstacle_states"], data["robot_states"],
            status == RobotState.STATUS_ARRIVED, status == RobotState.STATUS_ACTIVE,
            self.safety_filter, self.filter_robots, targets)
        self.stats.commands_filtered += int(replaced)
        return float(np.float32(speed)), float(np.float32(turn))

    def _send_command(self, msg) -> None:
        if not self._commands_matched and (
                self.pub_command.get_subscription_count() < self.command_readers):
            self._held_command = (msg, time.monotonic())
            self._match_timer.reset()
            return
        self._commands_matched = True
        self.pub_command.publish(msg)

    def _on_match_poll(self) -> None:
        if self._held_command is None:
            self._match_timer.cancel()
            return
        msg, since = self._held_command
        matched = self.pub_command.get_subscription_count() >= self.command_readers
        if not matched and time.monotonic() - since < COMMAND_MATCH_WAIT_S:
            return
        if not matched:
            self.get_logger().warning(
                f"command writer matched {self.pub_command.get_subscription_count()} of "
                f"{self.command_readers} readers after {COMMAND_MATCH_WAIT_S} s: sending anyway")
        self._match_timer.cancel()
        self._held_command = None
        self._commands_matched = True
        self.pub_command.publish(msg)

    # ---- training mode (issue 5 item 3): transitions out, policy updates in ------------------
    def _init_training(self, checkpoint: dict | None, group) -> None:
        from hrmr_msgs.msg import PolicyUpdate, Transition

        from hrmr_msgs_py.qos import EXPERIENCE_QOS, POLICY_QOS

        self.deterministic = False  # on-policy samples
        version = int(self.get_parameter("policy_version").value)
        if version < 0:
            version = int(checkpoint["counters"]["update"]) if checkpoint else 0
        self.training = RobotTrainingStats(version=version)
        weight = float(self.get_parameter("speed_entropy_weight").value)
        if weight < 0:  # the recipe the policy was trained with, as the trainer reads it
            weight = recipe_speed_entropy_weight(checkpoint)
        if not 0.0 <= weight <= 1.0:
            raise ValueError(f"speed_entropy_weight must be in [0, 1] (or -1), got {weight}")
        self.speed_entropy_weight = weight
        self._pending: dict | None = None  # the acted step whose outcome is not known yet
        self._next_policy: tuple | None = None  # (model, version, sha256) verified, not live
        self.pub_transition = self.create_publisher(
            Transition, topics.robot_topic(self.robot_id, topics.TRANSITION, group),
            EXPERIENCE_QOS,
        )
        self.auth.subscribe(self, PolicyUpdate, topics.POLICY_UPDATE, self._on_policy_update,
                            POLICY_QOS)

    def _training_observation(self, data: dict, key: tuple[int, int]) -> bool:
        """Between two steps: go live with a verified new policy, close the previous step's
        transition with the outcome this observation carries.  False: terminal, do not act."""
        if self.train:
            if self._next_policy is not None:
                self.model, version, sha = self._next_policy
                self._next_policy = None
                self.training.version = version
                self.training.updates_loaded += 1
                self.get_logger().info(f"policy version {version} live (sha256 {sha[:12]})")
            pending, self._pending = self._pending, None
            if pending is not None:
                if key == (pending["key"][0], pending["key"][1] + 1):
                    self._publish_transition(pending, data)
                else:
                    self.training.transitions_lost += 1
                    self._drop("transition without outcome (next observation missed)")
        if not data["terminal"]:
            return True
        if self._waiting:
            self._hop_timer.cancel()
            self._resend_timer.cancel()
            self._waiting = False
        self._key = key
        if self.train:  # the scene after the last step: the trainer bootstraps from it
            self._publish_transition({"data": data, "raw": np.zeros(2, np.float32),
                                      "speed": 0.0, "turn": 0.0, "target": -1,
                                      "previous_target": self._own_intent(key[0]),
                                      "previous_turn": self._previous_turn(key[0]),
                                      "log_prob": 0.0, "entropy": 0.0, "value": 0.0,
                                      "version": self.training.version}, data)
        return False

    def _remember_action(self, out, speed, turn) -> None:
        self._pending = {
            "key": self._key, "data": self._obs, "raw": out.raw.numpy().astype(np.float32),
            "speed": float(np.float32(speed.item())), "turn": float(np.float32(turn.item())),
            "target": int(out.target.item()), "previous_target": self._own,
            "previous_turn": self._own_turn,
            "log_prob": float(out.log_prob.item()),
            "entropy": float(objective_entropy(out, self.speed_entropy_weight).item()),
            "value": float(out.value.item()),
            "version": self.training.version,
        }

    def _publish_transition(self, step: dict, outcome: dict) -> None:
        from hrmr_msgs.msg import Transition

        self.pub_transition.publish(self.auth.sign(to_msg(Transition, {
            "stamp_ns": step["data"]["stamp_ns"], "robot_id": self.robot_id,
            "policy_version": step["version"], "observation": step["data"],
            "raw_action": step["raw"], "speed": step["speed"], "heading_change": step["turn"],
            "target_index": step["target"], "previous_target": step["previous_target"],
            "previous_heading_change": step["previous_turn"],
            "log_prob": step["log_prob"],
            "entropy": step["entropy"], "value": step["value"],
            "reward": float(outcome["reward"]), "done": bool(outcome["done"]),
            "truncated": bool(outcome["truncated"]),
        }), TRAINER))
        self.training.transitions_published += 1

    def _on_policy_update(self, msg) -> None:
        """Verify sha256 over the checkpoint bytes, load with weights_only, keep it ready for
        the next step.  A bad update is rejected (logged, counted); the current policy stays."""
        refused = self.auth.check(msg, "trainer", "policy update")
        if refused is not None:
            self.training.updates_rejected += 1
            self.get_logger().error(f"rejected a policy update: {refused}")
            return
        version = int(msg.version)
        if version <= self.training.version:
            return  # the one we run (transient local replays it to late joiners)
        try:
            model = verified_policy(msg, self.model.config,
                                    str(self.get_parameter("update_dir").value) or None)
        except PolicyUpdateError as err:
            self.training.updates_rejected += 1
            self.get_logger().error(f"rejected policy update v{version}: {err}; "
                                    f"keeping version {self.training.version}")
            return
        self._next_policy = (model, version, str(msg.sha256))

    def _forget_before(self, key: tuple[int, int]) -> None:
        """Drop slots before `key` and, now that the window is known, those too far ahead of
        it (kept before the first observation, they would crowd out real messages)."""
        for slot in [k for k in self._inbox if k[:2] < key or self._too_far_ahead(k)]:
            del self._inbox[slot]

    def _too_far_ahead(self, slot: tuple[int, int, int]) -> bool:
        if self._key is None:
            return False
        episode, step = self._key
        if slot[0] == episode:
            return slot[1] > step + self.future_steps
        return slot[0] > episode + EPISODES_AHEAD or slot[1] > self.future_steps

    def _warm_up(self) -> None:
        """One decision before the first step: torch's first calls are slow (lazy set-up), and a
        robot that misses its neighbours' hop deadline at step 0 acts on less information."""
        with torch.no_grad():
            state = local_encoding(self.model, local_observation(_warm_up_observation()))
            for _ in range(self.hops):
                q, k, v = state.message()
                state = communication_hop(self.model, state, (q[None], k[None], v[None]))
            act(self.model, state, deterministic=True)

    def _drop(self, why: str, err: Exception | None = None) -> None:
        self.stats.dropped[why] += 1
        if self.stats.dropped[why] in (1, 10, 100, 1000):
            detail = f": {err}" if err else ""
            self.get_logger().warning(
                f"dropped {self.stats.dropped[why]} x {why}{detail}"
            )


@dataclass
class RobotTrainingStats:
    version: int = 0
    transitions_published: int = 0
    transitions_lost: int = 0
    updates_loaded: int = 0
    updates_rejected: int = 0


class PolicyUpdateError(ValueError):
    """A PolicyUpdate that must not be loaded (says why)."""


def policy_update_bytes(msg, update_dir: str | None = None) -> bytes:
    """The checkpoint bytes of a PolicyUpdate: inline, or read from its file:// URI.

    A URI must name a regular file (a FIFO or device would block the robot's executor
    forever), under `update_dir` when given, of at most MAX_UPDATE_BYTES; it is opened
    non-blocking and read with a bound, so no message can freeze or exhaust the robot."""
    import os
    import stat
    from urllib.parse import unquote, urlparse

    if msg.uri:
        url = urlparse(msg.uri)
        if url.scheme != "file":
            raise PolicyUpdateError(f"unsupported URI {msg.uri!r} (only file://)")
        path = Path(unquote(url.path))
        if update_dir is not None:
            root = Path(update_dir).resolve()
            if not path.resolve().is_relative_to(root):
                raise PolicyUpdateError(f"{msg.uri}: not under the run's folder {root}")
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as err:
            raise PolicyUpdateError(f"cannot read {msg.uri}: {err}") from None
        try:
            info = os.fstat(fd)
            if not stat.S_ISREG(info.st_mode):
                raise PolicyUpdateError(f"{msg.uri}: not a regular file")
            if info.st_size > MAX_UPDATE_BYTES:
                raise PolicyUpdateError(
                    f"{msg.uri}: {info.st_size} bytes, more than {MAX_UPDATE_BYTES}")
            with os.fdopen(fd, "rb", closefd=False) as f:
                blob = f.read(MAX_UPDATE_BYTES + 1)
        except OSError as err:
            raise PolicyUpdateError(f"cannot read {msg.uri}: {err}") from None
        finally:
            os.close(fd)
        if len(blob) > MAX_UPDATE_BYTES:
            raise PolicyUpdateError(f"{msg.uri}: more than {MAX_UPDATE_BYTES} bytes")
        return blob
    if not len(msg.checkpoint):
        raise PolicyUpdateError("neither checkpoint bytes nor a URI")
    return bytes(msg.checkpoint)


def verified_policy(msg, running, update_dir: str | None = None):
    """The model of a PolicyUpdate after its sha256 matched, loaded with weights_only=True
    (`policies.checkpoint`) from a private copy of exactly the bytes that were hashed."""
    import hashlib
    import os
    import tempfile

    from policies.checkpoint import CheckpointError

    blob = policy_update_bytes(msg, update_dir)
    digest = hashlib.sha256(blob).hexdigest()
    if digest != str(msg.sha256).strip().lower():
        raise PolicyUpdateError(f"sha256 mismatch (announced {str(msg.sha256)[:16]}..., "
                                f"bytes hash to {digest[:16]}...)")
    fd, tmp = tempfile.mkstemp(suffix=".pt", prefix="hrmr-policy-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        model, _ = load_model(tmp)
    except CheckpointError as err:
        raise PolicyUpdateError(str(err).replace(tmp, "<update>")) from None
    finally:
        os.unlink(tmp)
    from policies.config import to_dict

    new, old = to_dict(model.config), to_dict(running)
    changed = {k: (old[k], new[k]) for k in old if old[k] != new[k]}
    if changed:  # another team's or another architecture's weights, even with a valid sha256
        detail = ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in sorted(changed.items()))
        raise PolicyUpdateError(f"model_config differs from the running policy's: {detail}")
    return model.eval()


def _warm_up_observation() -> dict:
    """A lone robot's observation: enough to run every layer once before the first step."""
    ego = {"stamp_ns": 0, "id": 0, "position": np.zeros(2), "velocity": np.zeros(2),
           "heading": 0.0, "radius": 0.1, "claimed_target": -1, "status": 0}
    return {"ego": ego, "robot_states": np.zeros((1, 6)) + [0.5, 0, 0, 0, 0, 0.1],
            "robot_status": np.zeros(1, np.uint8), "robot_intents": np.zeros(1, np.int32),
            "obstacle_states": np.zeros((1, 5)) + 0.1,
            "target_positions": np.ones((2, 2)), "target_claimed_by": np.full(2, -1),
            "v_pref": 0.2, "step": 0, "step_limit": 1}


def local_observation(data: dict, own_intent: int = -1, last_turn: float = 0.0) -> TorchObs:
    """One robot's model input from its Observation plain data, through the same
    `build_local_observation` the batched core uses (ego as row 0, observed robots after);
    `own_intent` is the target of the robot's own last command (-1: none yet), `last_turn`
    that command's heading change over max_turn (0: none yet)."""
    ego = data["ego"]
    ego_row = np.array([[*ego["position"], *ego["velocity"], ego["heading"], ego["radius"]]])
    robot_states = np.concatenate([ego_row, data["robot_states"]], axis=0)[None]
    status = np.concatenate([[ego["status"]], data["robot_status"]])[None]
    obstacles = data["obstacle_states"][None]
    local = build_local_observation(
        robot_states,
        status == RobotState.STATUS_ARRIVED,
        status == RobotState.STATUS_ACTIVE,
        obstacles,
        np.ones(obstacles.shape[:2], dtype=bool),
        data["target_positions"][None],
        (data["target_claimed_by"] >= 0)[None],
        float(data["v_pref"]),
        np.array([data["step"] / data["step_limit"]]),
        np.inf,  # the simulator sent only what is within detection range
        0.0,
        robot_intent=np.concatenate([[own_intent], data["robot_intents"]])[None],
        last_turn=np.concatenate([[last_turn], np.zeros(len(data["robot_states"]))])[None],
    )
    return TorchObs.from_numpy(local).robot(0, 0)


def _override(overrides: list[Parameter], name: str, default):
    for p in overrides:
        if p.name == name:
            return p.value
    return default
