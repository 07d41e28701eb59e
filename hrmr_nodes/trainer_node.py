"""The trainer node: robots' Transitions in, MEPPO updates, PolicyUpdates out (SPEC sections 5-6).

Flow.  A robot in training mode acts on observation t, and when observation t+1 arrives (its
`reward`/`done`/`truncated` fields are the simulator's outcome of step t) publishes the
Transition of step t.  After a robot's last step of an episode the simulator sends it a
*terminal* observation; the robot closes its transition with it and forwards it as a terminal
Transition (no action), the scene the trainer bootstraps truncated returns from.

The trainer groups transitions by (group, episode, step, terminal) into *scenes*: the batched
form of the model needs all robots of a step together (communication couples them).  A scene
is complete when every robot of its `present_ids` sent one.  A complete scene is *ready* when
the values it needs after it are known: the next scene of the episode (for robots that go on)
or the terminal scene (for robots cut off by the step limit).  Every `steps_per_update` ready
scenes become one `policies.meppo.Rollout` (B = 1, T = scenes, segments of consecutive steps;
a segment end stops the return, with gamma V(next scene) added where it goes on, exactly as
`hrmr train` bootstraps) and go through `policies.trainer.Trainer.apply_update`, the same code
as `hrmr train`.  The checkpoint (resumable by `hrmr train --resume`) is written atomically, and
a `PolicyUpdate` (version = update counter, sha256 of the file's bytes) announces it.

Accounting: every Transition received ends in exactly one of used, dropped[reason] (malformed,
duplicate, stale version, incomplete step, successor lost, late) or pending (still buffered),
so received == used + dropped + pending; the summary line says it.
"""

from __future__ import annotations

import hashlib
import os
import signal
import sys
import time
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from hrmr_msgs.msg import PolicyUpdate, RobotState, Transition
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from hrmr_msgs_py import topics
from hrmr_msgs_py.auth import Authenticator
from hrmr_msgs_py.convert import MessageError, from_msg, to_msg
from hrmr_msgs_py.qos import EXPERIENCE_QOS, POLICY_QOS
from hrmr_nodes.launcher_watch import launcher_watch
from hrmr_nodes.robot_node import local_observation
from hrmr_nodes.teardown import bounded_teardown
from policies.meppo import Rollout
from policies.model import TorchObs, batched_forward
from policies.trainer import Trainer
from sim_node.observation import EGO_DIM, OBST_DIM, ROBOT_DIM, TARGET_DIM

PARAMETERS: dict[str, tuple[object, str]] = {
    "policy": ("", "checkpoint to start from (`hrmr train` format: weights, optimiser, counters)"),
    "output": ("", "checkpoint written (atomically) after every update"),
    "steps_per_update": (64, "ready scenes (all robots of one step) per MEPPO update"),
    "groups": ([-1], "simulator groups to read (topics /env_<k>/...); -1: the default group"),
    "robots": (0, "robots per group (0: the starting checkpoint's scenario's)"),
    "max_version_lag": (1, "accept transitions at most this many versions old (0: on-policy; "
                        "1 keeps what arrives while an update runs, the PPO ratio corrects it)"),
    "update_in_thread": (True, "run each update in a thread of its own, so that transitions "
                         "keep arriving (and, in one process, robots keep acting) meanwhile"),
    "inline": (False, "send the checkpoint bytes in the PolicyUpdate (robots on other hosts)"),
    "keep_versions": (3, "announced checkpoint files kept next to `output`"),
    "scene_timeout": (10.0, "wall seconds before a step still missing transitions is dropped"),
    "keyring": ("", "the run's keyring folder (messages signed and checked); empty: insecure"),
    "run_id": (0, "the launch's id in every Auth block (0: the keyring's own run id)"),
}
REASONS = ("malformed", "unauthenticated", "duplicate", "stale version", "future version",
           "incomplete step", "successor lost", "late")
_GAP = 3  # a scene still incomplete when one this many steps later is complete: dropped


@dataclass
class Scene:
    transitions: dict[int, dict] = field(default_factory=dict)
    present: set[int] = field(default_factory=set)
    first_seen: float = 0.0
    min_version: int = 1 << 31

    @property
    def complete(self) -> bool:
        return bool(self.present) and self.present <= set(self.transitions)


@dataclass
class Accounting:
    received: int = 0
    used: int = 0
    dropped: Counter = field(default_factory=Counter)
    by_version: Counter = field(default_factory=Counter)
    by_lag: Counter = field(default_factory=Counter)
    """accepted transitions by policy lag (the trainer's version minus theirs, when used)"""
    during_update: int = 0
    """transitions received while an update ran (kept for the next within the lag)"""
    updates: int = 0
    scenes_used: int = 0
    update_wall_s: list[float] = field(default_factory=list)
    started: float = field(default_factory=time.monotonic)
    first_at: float = 0.0
    last_at: float = 0.0
    """monotonic times of the first and last transition received"""
    per_group: dict = field(default_factory=dict)
    """group -> Counter of received, used, dropped (pending: the group's buffered scenes)"""

    def group(self, group: int) -> Counter:
        return self.per_group.setdefault(group, Counter())


class TrainerNode(Node):
    def __init__(self, parameter_overrides: list[Parameter] | None = None, context=None):
        super().__init__("trainer", parameter_overrides=parameter_overrides or [],
                         context=context)
        for name, (default, description) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=True))  # read once, at start
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        if not p["policy"]:
            raise ValueError("policy: the checkpoint to start from is required")
        if not p["output"]:
            raise ValueError("output: a checkpoint path to write is required")
        for name in ("steps_per_update", "keep_versions"):
            if p[name] < 1:
                raise ValueError(f"{name}: must be >= 1, got {p[name]}")
        if p["max_version_lag"] < 0 or p["scene_timeout"] <= 0 or p["robots"] < 0:
            raise ValueError("max_version_lag and robots must be >= 0, scene_timeout > 0")
        self.params = p
        self.auth = Authenticator.for_node(str(p["keyring"]), "trainer",
                                           int(p["run_id"]))
        self.output = Path(p["output"])
        # A restarted trainer resumes from its own last checkpoint, so that version numbers
        # never go back (robots ignore versions <= theirs; announced files must not change).
        start = self.output if self.output.is_file() else Path(p["policy"])
        self.trainer = Trainer.from_checkpoint(start, weights_only_ok=True)  # CheckpointError
        if start == self.output:
            self.get_logger().info(f"resuming from its own last checkpoint {self.output}")
        if self.trainer.fresh_optimizer:
            self.get_logger().info(f"{start} has weights only (a shipped policy): starting a "
                                   "fresh optimiser")
        if self.trainer.meppo_config.speed_entropy_weight != 1.0:
            # the robots weight the entropy they report alike (their speed_entropy_weight
            # parameter, from the same checkpoint's recipe or set by the launcher)
            self.get_logger().info(
                f"speed entropy weighted {self.trainer.meppo_config.speed_entropy_weight}")
        if self.trainer.meppo_config.lr_final is not None:
            self.get_logger().info(
                f"step size {self.trainer.learning_rate_at(self.trainer.global_step):g} now, "
                f"decaying to {self.trainer.meppo_config.lr_final:g} at step "
                f"{self.trainer.run_config.total_steps} (the checkpoint's --lr-final schedule)")
        if self.trainer.meppo_config.teacher_weight > 0:
            # the teacher labels each step from the batched simulator's state (policies.
            # safety_filter); the Transitions the robots send carry no such labels
            self.get_logger().warning(
                f"the checkpoint's recipe has the safety teacher (weight "
                f"{self.trainer.meppo_config.teacher_weight:g}); over ROS it is not applied: "
                "MEPPO alone")
        self.gamma = float(self.trainer.meppo_config.gamma)
        self.version = int(self.trainer.update_index)
        self.groups = [int(g) for g in p["groups"]]
        self.accounting = Accounting()
        self.scenes: dict[tuple, Scene] = {}
        self.closed: dict[tuple, str] = {}  # finished scene key -> "used" or the drop reason
        self.last_parts: dict = {}
        self._pool = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="trainer-update")
                      if p["update_in_thread"] else None)
        self._inflight: tuple[Future, list[tuple], list[tuple]] | None = None
        """the update running in the pool, its scenes and their successors; while it runs no
        scene is judged or chosen (`_progress` waits), so none is taken twice"""
        self.pub_update = self.create_publisher(PolicyUpdate, topics.POLICY_UPDATE, POLICY_QOS)
        for group in self.groups:
            g = None if group < 0 else group
            for i in range(p["robots"] or int(self.trainer.scenario.num_robots)):
                self.auth.subscribe(
                    self, Transition, topics.robot_topic(i, topics.TRANSITION, g),
                    lambda msg, group=group, i=i: self._on_transition(group, i, msg),
                    EXPERIENCE_QOS,
                )
        self.create_timer(0.1, self._on_timer)  # also: an update that ended is announced
        self.get_logger().info(
            f"training from {p['policy']} (version {self.version}), "
            f"{p['steps_per_update']} steps per update, groups {self.groups}, "
            f"writing {self.output}"
        )

    # ---- intake ------------------------------------------------------------------------------
    def _on_transition(self, group: int, robot: int, msg: Transition) -> None:
        acc = self.accounting
        acc.received += 1
        acc.group(group)["received"] += 1
        acc.last_at = time.monotonic()
        acc.first_at = acc.first_at or acc.last_at
        refused = self.auth.check(msg, f"robot_{robot}", f"transition {group} {robot}")
        if refused is not None:
            self._drop_one(group, "unauthenticated", refused)
            return
        try:
            data = from_msg(msg)
        except MessageError as err:
            self._drop_one(group, "malformed", err)
            return
        obs = data["observation"]
        if data["robot_id"] != robot or obs["ego"]["id"] != robot:
            self._drop_one(group, "malformed",
                           f"robot id {data['robot_id']} on robot_{robot}'s topic")
            return
        if not obs["terminal"] and not 0 <= data["target_index"] < len(obs["target_positions"]):
            self._drop_one(group, "malformed", f"target index {data['target_index']} out of range")
            return
        if int(data["policy_version"]) > self.version:  # no such policy was published
            self._drop_one(group, "future version", f"version {data['policy_version']} > "
                           f"{self.version}")
            return
        acc.by_version[int(data["policy_version"])] += 1
        acc.during_update += self._inflight is not None
        key = (group, int(obs["episode"]), int(obs["step"]), bool(obs["terminal"]))
        if key in self.closed:
            reason = self.closed[key]
            self._drop_one(group, "late" if reason == "used" else reason)
            return
        scene = self.scenes.get(key)
        if scene is None:
            scene = self.scenes[key] = Scene(first_seen=time.monotonic())
        if robot in scene.transitions:
            self._drop_one(group, "duplicate")
            return
        scene.transitions[robot] = data
        scene.present |= {int(j) for j in obs["present_ids"]} | {robot}
        if not obs["terminal"]:
            scene.min_version = min(scene.min_version, int(data["policy_version"]))
        # No `_progress` here: it sorts and scans every buffered scene, so calling it per
        # message made intake quadratic in steps_per_update; the 10 Hz timer judges them.

    def _drop_one(self, group: int, reason: str, detail=None) -> None:
        self.accounting.dropped[reason] += 1
        self.accounting.group(group)["dropped"] += 1
        if detail is not None and self.accounting.dropped[reason] in (1, 10, 100, 1000):
            self.get_logger().warning(f"dropped {self.accounting.dropped[reason]} x {reason}: "
                                      f"{detail}")

    def _close(self, key: tuple, reason: str) -> None:
        scene = self.scenes.pop(key)
        self.closed[key] = reason
        if reason == "used":
            self.accounting.used += len(scene.transitions)
        else:
            self.accounting.dropped[reason] += len(scene.transitions)
        self.accounting.group(key[0])["used" if reason == "used" else "dropped"] += len(
            scene.transitions)

    def _on_timer(self) -> None:
        self._progress()

    # ---- scenes -> updates -------------------------------------------------------------------
    def _progress(self) -> None:
        if self._inflight is not None:
            if not self._inflight[0].done():
                return  # transitions are buffered; scenes are judged once the version is known
            self._finish_update()
        now = time.monotonic()
        oldest_ok = self.version - int(self.params["max_version_lag"])
        newest_complete: dict[int, tuple[int, int]] = {}
        for (g, e, t, _term), scene in self.scenes.items():
            if scene.complete:
                newest_complete[g] = max(newest_complete.get(g, (-1, -1)), (e, t))
        for key in sorted(self.scenes):
            scene = self.scenes[key]
            g, e, t, terminal = key
            if not terminal and scene.min_version < oldest_ok:
                self._close(key, "stale version")
            elif not scene.complete and (
                now - scene.first_seen > float(self.params["scene_timeout"])
                or newest_complete.get(g, (-1, -1)) >= (e, t + _GAP)
            ):
                self._close(key, "incomplete step")
        ready = self._ready_scenes()
        size = int(self.params["steps_per_update"])
        if len(ready) >= size:
            # Exactly `size` scenes, oldest policy first: an update of every ready scene grew
            # with the backlog (2,861 steps in one update of a 1,024-step run), which changes
            # the step size per transition; the rest wait for the next update.  Within an
            # episode this order is step order (versions only grow), so a chosen scene's
            # successor is chosen or still buffered.
            ready.sort(key=lambda k: (self.scenes[k].min_version, self.scenes[k].first_seen, k))
            self._update(ready[:size])

    def _needs(self, key: tuple) -> tuple[bool, bool]:
        """(needs the next scene, needs the terminal scene) for the values after `key`."""
        scene = self.scenes[key]
        nxt = cut = False
        for data in scene.transitions.values():
            if data["observation"]["ego"]["status"] != RobotState.STATUS_ACTIVE:
                continue  # not acting: no return of its own here
            if not data["done"]:
                nxt = True
            elif data["truncated"]:
                cut = True  # possibly cut off by the step limit: the terminal scene says
        return nxt, cut

    def _ready_scenes(self) -> list[tuple]:
        """Complete, fresh scenes, in order within each episode, whose successors are known;
        a scene whose successor was dropped is dropped too ("successor lost")."""
        ready = []
        blocked: set[tuple[int, int]] = set()
        for key in sorted(self.scenes):
            g, e, t, terminal = key
            if terminal or (g, e) in blocked:
                continue
            scene = self.scenes[key]
            if not scene.complete:
                blocked.add((g, e))
                continue
            nxt, cut = self._needs(key)
            ok = True
            for flag, succ in ((nxt, (g, e, t + 1, False)), (cut, (g, e, t + 1, True))):
                if not flag:
                    continue
                if succ in self.closed and self.closed[succ] != "used":
                    self._close(key, "successor lost")
                    ok = False
                    break
                unknown = succ not in self.scenes or not self.scenes[succ].complete
                if unknown and succ not in self.closed:
                    ok = False
                    break
            if key not in self.scenes:
                continue
            if not ok:
                blocked.add((g, e))
                continue
            ready.append(key)
        return ready

    def _update(self, keys: list[tuple]) -> None:
        """Start an update on `keys` (in the pool, or here when `update_in_thread` is off);
        `_finish_update` closes its scenes and announces the new version."""
        keys = sorted(keys)
        chosen = set(keys)
        successors = []
        for g, e, t, _ in keys:
            for term in (False, True):
                succ = (g, e, t + 1, term)
                if succ not in chosen and succ in self.scenes and self.scenes[succ].complete:
                    successors.append(succ)
        # copies: transitions that arrive meanwhile go to the node's scenes, not to these
        scenes = [_copy_scene(self.scenes[k]) for k in keys]
        after = {k: _copy_scene(self.scenes[k]) for k in successors}
        if self._pool is None:
            future: Future = Future()
            future.set_result(self._apply(scenes, keys, after))
        else:
            future = self._pool.submit(self._apply, scenes, keys, after)
        self._inflight = (future, keys, successors)
        if self._pool is None:
            self._finish_update()

    def _apply(self, scenes: list[Scene], keys: list[tuple], after: dict) -> tuple:
        """The update itself (in the pool thread): rollout, MEPPO, checkpoint file."""
        started = time.perf_counter()
        rollout = build_rollout(scenes, keys, after, self.trainer.model, self.gamma)
        parts, alpha = self.trainer.apply_update(rollout, len(keys))
        self.trainer.save(self.output)
        return parts, alpha, time.perf_counter() - started

    def _finish_update(self) -> None:
        future, keys, successors = self._inflight
        self._inflight = None
        parts, alpha, wall = future.result()  # an exception in the update surfaces here
        for key in keys:
            for data in self.scenes[key].transitions.values():
                self.accounting.by_lag[self.version - int(data["policy_version"])] += 1
            self._close(key, "used")
        for key in successors:  # terminal scenes served their purpose
            if key[3] and key in self.scenes:
                self._close(key, "used")
        self.version = int(self.trainer.update_index)
        sha, nbytes = self._write_and_announce()
        acc = self.accounting
        acc.updates += 1
        acc.scenes_used += len(keys)
        acc.update_wall_s.append(wall)
        self.last_parts = parts
        self.get_logger().info(
            f"update {acc.updates} -> version {self.version}: {len(keys)} steps, "
            f"reward_ex {parts['reward_ex']:.4f}, loss {parts['loss']:.4f}, entropy "
            f"{parts['entropy']:.3f}, alpha {alpha:.4f}, {1e3 * wall:.0f} ms; published "
            f"sha256 {sha[:12]} ({nbytes} bytes); {self.accounting_text()}"
        )

    def finish(self, timeout_s: float = 120.0) -> None:
        """At shutdown: let a running update end (its checkpoint complete) and account it."""
        if self._inflight is not None:
            try:
                self._inflight[0].result(timeout=timeout_s)
                self._finish_update()
            except Exception as err:  # noqa: BLE001 - shutting down: said, not raised
                print(f"trainer: the last update did not finish: {err!r}", file=sys.stderr)
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    def close(self) -> None:
        self.finish()

    def _write_and_announce(self) -> tuple[str, int]:
        """The checkpoint `_apply` wrote to `output`, copied to the announced per-version file
        atomically; publish."""
        blob = self.output.read_bytes()
        sha = hashlib.sha256(blob).hexdigest()
        announced = version_path(self.output, self.version)
        tmp = announced.with_name(announced.name + ".tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, announced)
        old = version_path(self.output, self.version - int(self.params["keep_versions"]))
        old.unlink(missing_ok=True)
        inline = bool(self.params["inline"])
        self.pub_update.publish(self.auth.sign(to_msg(PolicyUpdate, {
            "stamp_ns": self.get_clock().now().nanoseconds, "version": self.version,
            "sha256": sha, "uri": "" if inline else announced.resolve().as_uri(),
            "checkpoint": np.frombuffer(blob, dtype=np.uint8) if inline
            else np.zeros(0, np.uint8),
        }), [*self.auth.robots(), "simulator"]))  # simulators pace on it
        return sha, len(blob)

    # ---- reporting ---------------------------------------------------------------------------
    def pending(self) -> int:
        return sum(len(s.transitions) for s in self.scenes.values())

    def accounting_text(self) -> str:
        acc = self.accounting
        dropped = {r: acc.dropped[r] for r in REASONS if acc.dropped[r]}
        total = acc.used + sum(dropped.values()) + self.pending()
        check = "adds up" if total == acc.received else f"MISMATCH ({total})"
        return (f"received {acc.received}, used {acc.used}, dropped {sum(dropped.values())} "
                f"{dropped}, pending {self.pending()} ({check})")

    def group_accounting_text(self) -> str:
        """Per group: received = used + dropped + pending, checked."""
        parts = []
        for g, c in sorted(self.accounting.per_group.items()):
            pending = sum(len(s.transitions) for k, s in self.scenes.items() if k[0] == g)
            ok = c["used"] + c["dropped"] + pending == c["received"]
            parts.append(f"{'default' if g < 0 else f'env_{g}'}: received {c['received']}, "
                         f"used {c['used']}, dropped {c['dropped']}, pending {pending} "
                         f"({'adds up' if ok else 'MISMATCH'})")
        return "; ".join(parts)

    def summary_line(self) -> str:
        acc = self.accounting
        wall = time.monotonic() - acc.started
        mean_ms = 1e3 * float(np.mean(acc.update_wall_s)) if acc.update_wall_s else 0.0
        return (f"trainer: {acc.updates} updates, version {self.version}, {acc.scenes_used} "
                f"steps; transitions {self.accounting_text()}; by policy version "
                f"{dict(sorted(acc.by_version.items()))}; used by policy lag "
                f"{dict(sorted(acc.by_lag.items()))}; {acc.during_update} received during "
                f"updates; {acc.received / max(wall, 1e-9):.1f} transitions/s over {wall:.1f} s, "
                f"{acc.received / max(acc.last_at - acc.first_at, 1e-9):.1f} while they "
                f"flowed ({acc.last_at - acc.first_at:.1f} s), {mean_ms:.0f} ms per update; "
                f"by group [{self.group_accounting_text()}]")


def _copy_scene(scene: Scene) -> Scene:
    return Scene(dict(scene.transitions), set(scene.present), scene.first_seen,
                 scene.min_version)


def version_path(output: Path, version: int) -> Path:
    """The announced checkpoint of one version, next to `output`: <stem>.v<version><suffix>."""
    return output.with_name(f"{output.stem}.v{version}{output.suffix or '.pt'}")


# ---- scenes -> batched tensors (pure functions) ------------------------------------------------
def _pad(x: torch.Tensor, rows: int) -> torch.Tensor:
    out = torch.zeros((rows, *x.shape[1:]), dtype=x.dtype)
    out[: x.shape[0]] = x
    return out


def scene_tensors(scenes: list[Scene], n: int, r: int, o: int, t: int) -> TorchObs:
    """Scenes -> TorchObs with leading (S, 1, n): robot i in row i, each row built from that
    robot's own Observation and previous target by `local_observation` (the robot node's
    model input, through `build_local_observation`), padded; comm_mask from the radio
    neighbour tables."""
    s = len(scenes)
    ego = torch.zeros((s, n, EGO_DIM))
    robots = torch.zeros((s, n, r, ROBOT_DIM))
    robots_mask = torch.zeros((s, n, r), dtype=torch.bool)
    obst, obst_mask = torch.zeros((s, n, o, OBST_DIM)), torch.zeros((s, n, o), dtype=torch.bool)
    targ, targ_mask = torch.zeros((s, n, t, TARGET_DIM)), torch.ones((s, n, t), dtype=torch.bool)
    active = torch.zeros((s, n), dtype=torch.bool)
    comm = torch.zeros((s, n, n), dtype=torch.bool)
    for k, scene in enumerate(scenes):
        for i, data in scene.transitions.items():
            obs = data["observation"]
            lo = local_observation(obs, int(data["previous_target"]),
                                   float(data["previous_heading_change"]) / float(obs["max_turn"]))
            ego[k, i] = lo.ego
            robots[k, i], robots_mask[k, i] = _pad(lo.robots, r), _pad(lo.robots_mask, r)
            obst[k, i], obst_mask[k, i] = _pad(lo.obstacles, o), _pad(lo.obstacles_mask, o)
            targ[k, i], targ_mask[k, i] = _pad(lo.targets, t), _pad(lo.targets_mask, t)
            active[k, i] = lo.active
            for j in obs["comm_neighbor_ids"]:
                if int(j) in scene.transitions and int(j) != i:
                    comm[k, i, int(j)] = True
    tobs = TorchObs(ego, robots, robots_mask, obst, obst_mask, targ, targ_mask, active, comm)
    return tobs.map(lambda x: x.unsqueeze(1))


def build_rollout(scenes: list[Scene], keys: list[tuple], successors: dict[tuple, Scene],
                  model, gamma: float) -> Rollout:
    """The `policies.meppo.Rollout` (T = len(scenes), B = 1) of ready scenes sorted by key.

    Consecutive steps of one episode chain through GAE; at the end of each run the return
    stops (`done`), and robots whose return goes on get gamma * V(next scene) as bootstrap
    (V from `model`, as `hrmr train` bootstraps with its rollout's model)."""
    everything = list(scenes) + list(successors.values())
    ids = [i for sc in everything for i in sc.transitions]
    n = max(ids) + 1
    dims = [(len(d["observation"]["robot_ids"]), len(d["observation"]["obstacle_ids"]),
             len(d["observation"]["target_positions"]))
            for sc in everything for d in sc.transitions.values()]
    r, o, t = (max(max(x[0] for x in dims), n - 1, 0), max(max(x[1] for x in dims), 1),
               max(x[2] for x in dims))
    obs = scene_tensors(scenes, n, r, o, t)
    s = len(scenes)
    raw = torch.zeros((s, 1, n, 2))
    target = torch.zeros((s, 1, n), dtype=torch.int64)
    log_prob, value, entropy, reward, bootstrap = (torch.zeros((s, 1, n)) for _ in range(5))
    done = torch.zeros((s, 1, n), dtype=torch.bool)
    for k, scene in enumerate(scenes):
        for i, d in scene.transitions.items():
            raw[k, 0, i] = torch.from_numpy(np.asarray(d["raw_action"], dtype=np.float32))
            target[k, 0, i] = max(int(d["target_index"]), 0)
            log_prob[k, 0, i], value[k, 0, i] = d["log_prob"], d["value"]
            entropy[k, 0, i], reward[k, 0, i] = d["entropy"], d["reward"]
            done[k, 0, i] = bool(d["done"])
    succ_keys = list(successors)
    succ_values = None
    if succ_keys:
        succ_obs = scene_tensors([successors[k] for k in succ_keys], n, r, o, t)
        with torch.no_grad():
            succ_values = batched_forward(model, succ_obs.map(lambda x: x[:, 0])).value
    chosen = set(keys)
    for k, (g, e, st, _) in enumerate(keys):
        if (g, e, st + 1, False) in chosen:
            continue  # the next step is in this rollout: GAE chains to it
        for i, d in scenes[k].transitions.items():
            if d["observation"]["ego"]["status"] != RobotState.STATUS_ACTIVE:
                continue
            succ = (g, e, st + 1, bool(d["done"]))
            if d["done"] and not d["truncated"]:
                continue
            if succ not in successors or i not in successors[succ].transitions:
                continue
            nxt = successors[succ].transitions[i]["observation"]["ego"]["status"]
            if d["done"] and nxt != RobotState.STATUS_ACTIVE:
                continue  # arrived or collided in the last step: the return really ended
            bootstrap[k, 0, i] = gamma * succ_values[succ_keys.index(succ), i]
        done[k, 0] = True
    return Rollout(obs=obs, raw=raw, target=target, log_prob=log_prob, value=value,
                   entropy=entropy, reward=reward, done=done, valid=obs.active.clone(),
                   last_value=torch.zeros((1, n)), bootstrap=bootstrap)


def main(argv: list[str] | None = None) -> int:
    """`python -m hrmr_nodes.trainer_node --ros-args -p policy:=... -p output:=...`."""
    argv = list(sys.argv if argv is None else argv)
    torch.set_num_threads(1)
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    stop: list[int] = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        node = TrainerNode()
    except (ValueError, OSError) as err:
        print(f"trainer: error: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    orphaned = launcher_watch("trainer", stop)
    try:
        while rclpy.ok() and not stop:
            executor.spin_once(timeout_sec=0.05)
            orphaned()
    except ExternalShutdownException:
        pass
    finally:
        node.finish()
        print(node.summary_line(), flush=True)
        bounded_teardown("trainer", node)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
