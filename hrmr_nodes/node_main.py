"""Process entry point of one node: `python -m hrmr_nodes.node_main simulator|robot [ROS args]`.

Parameters come as ROS parameters (`--ros-args -p name:=value`, `--params-file file.yaml`).
The simulator process exits 0 when its episodes are done; a robot process runs until it is
interrupted (SIGINT/SIGTERM from the launcher).  A bad parameter ends the process with status
2 and a one-line message naming it.

Start-up handshake with the launcher (options before `--ros-args`), so that no step begins
before every DDS endpoint a step needs is matched:
- `robot --ready-file F --comm-readers N [--transition-readers M]`: the robot writes F once its
  own /comm writer is matched by N readers (every robot, itself included) and, when training,
  its Transition writer by M readers (the trainer).  Matching is what each writer itself sees,
  so a message sent after F exists reaches every reader; what the rest of the graph shows
  (`count_subscribers`) does not mean that.
- `simulator --start-file F`: the simulator imports everything, then waits for F before it
  creates its node (the launcher creates F once every robot is ready).

A node the launcher started stops by itself once the launcher is gone
(`hrmr_nodes.launcher_watch`).
"""

from __future__ import annotations

import os
import signal
import sys
import time

from hrmr_nodes.launcher_watch import launcher_watch
from hrmr_nodes.teardown import bounded_teardown, exit_process


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    if len(argv) < 2 or argv[1] not in ("simulator", "robot"):
        print("usage: python -m hrmr_nodes.node_main simulator|robot [--ros-args ...]",
              file=sys.stderr)
        return 2
    kind = argv.pop(1)
    try:
        argv, handshake = _handshake_options(argv)
    except ValueError as err:
        print(f"{kind}: error: {err}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)  # many node processes share few cores: no intra-op threads
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=argv)
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    orphaned = launcher_watch(kind, stop)
    try:
        _import_node_class(kind)
        if "start_file" in handshake:
            _wait_for_file(handshake["start_file"], stop, orphaned=orphaned)
            if stop:  # the launcher is gone, or SIGTERM, before the run began
                rclpy.try_shutdown()
                return 0
        node = _make_node(kind)
    except (ValueError, OSError) as err:  # ConfigError, CheckpointError are ValueErrors
        print(f"{kind}: error: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = _executor(SingleThreadedExecutor)
    executor.add_node(node)
    ready = _readiness(node, handshake)
    profiler = _profiler(node)
    try:
        while rclpy.ok() and not stop and not getattr(node, "finished", False):
            executor.spin_once(timeout_sec=0.05)
            if ready is not None:
                ready = ready()
            orphaned()
        if getattr(node, "finished", False):  # let the last EpisodeResult reach its readers
            node.pub_result.wait_for_all_acked(Duration(seconds=5))
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if profiler is not None:
            profiler.disable()
            profiler.dump_stats(profiler.hrmr_path)
        line = report_line(node)
        if line:
            print(line, flush=True)
        bounded_teardown(kind, node, executor=executor)
    return 0


_HANDSHAKE = {"--ready-file": ("ready_file", str), "--start-file": ("start_file", str),
              "--comm-readers": ("comm_readers", int),
              "--transition-readers": ("transition_readers", int)}


def _handshake_options(argv: list[str]) -> tuple[list[str], dict]:
    """The launcher's handshake options (before `--ros-args`) and the rest of argv."""
    end = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    options, rest, i = {}, argv[:1], 1
    while i < end:
        if argv[i] not in _HANDSHAKE or i + 1 >= end:
            raise ValueError(f"unknown option {argv[i]!r}")
        name, kind = _HANDSHAKE[argv[i]]
        options[name] = kind(argv[i + 1])
        i += 2
    return rest + argv[end:], options


def _wait_for_file(path: str, stop: list, timeout_s: float = 300.0,
                   orphaned=lambda: None) -> None:
    """Until the launcher creates `path` (bounded: a launcher that died is not waited for)."""
    end = time.monotonic() + timeout_s
    while not stop and not os.path.exists(path) and time.monotonic() < end:
        time.sleep(0.02)
        orphaned()


def _readiness(node, handshake: dict):
    """A check to call while spinning: writes the ready file once the robot's writers are
    matched; returns the check to call next time (None when done or not asked for)."""
    path = handshake.get("ready_file")
    if path is None:
        return None
    comm = int(handshake.get("comm_readers", 0))
    transitions = int(handshake.get("transition_readers", 0))

    def check():
        if node.pub_comm.get_subscription_count() < comm:
            return check
        if transitions and (getattr(node, "pub_transition", None) is None
                            or node.pub_transition.get_subscription_count() < transitions):
            return check
        from pathlib import Path

        Path(path).touch()
        return None

    return check()


def _import_node_class(kind: str) -> None:
    """The node's module imported before any waiting (its import is most of a start-up)."""
    if kind == "simulator":
        import sim_node.ros_node  # noqa: F401
    else:
        import hrmr_nodes.robot_node  # noqa: F401


def _executor(fallback):
    """rclpy's EventsExecutor where there is one: a robot takes N x K messages a step from the
    shared /comm channel, and the SingleThreadedExecutor's per-callback wait-set rebuild and
    task bookkeeping in Python cost more than the robot's own work (`hrmr bench ros`)."""
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return fallback()
    return EventsExecutor()


def _profiler(node):
    """With HRMR_PROFILE_DIR set, profile this node's spinning (cProfile) into
    DIR/<node>.prof: where a node's time goes in a process-per-node run."""
    import os

    folder = os.environ.get("HRMR_PROFILE_DIR")
    if not folder:
        return None
    import cProfile
    from pathlib import Path

    Path(folder).mkdir(parents=True, exist_ok=True)
    name = f"robot_{node.robot_id}" if hasattr(node, "robot_id") else node.get_name()
    profiler = cProfile.Profile()
    profiler.hrmr_path = str(Path(folder) / f"{name}.prof")
    profiler.enable()
    return profiler


def _make_node(kind: str):
    if kind == "simulator":
        from sim_node.ros_node import SimulatorNode

        return SimulatorNode()
    from hrmr_nodes.robot_node import RobotNode

    return RobotNode()


def report_line(node) -> str | None:
    """One line of what a node counted, printed when it stops (the launcher collects these)."""
    stats = getattr(node, "stats", None)
    if stats is None:
        return None
    if hasattr(node, "robot_id"):
        return (f"robot_{node.robot_id}: {stats.steps} decisions, {stats.messages_used} "
                f"messages used, {stats.messages_missing} missing at deadline, "
                f"{stats.messages_resent} resent, dropped "
                f"{dict(stats.dropped)}{_filtered(node)}{_training(node)}{_auth(node)}")
    return (f"simulator: {stats.steps} steps{_stepping(stats)}, {stats.robots_held} robot-steps "
            f"held, commands dropped {stats.commands_dropped}{_paced(stats)}{_auth(node)}"
            f"{_window(stats)}")


def _filtered(node) -> str:
    if not getattr(node, "safety_filter", 0):
        return ""
    return f", {node.stats.commands_filtered} commands replaced by the safety filter"


def _paced(stats) -> str:
    if not stats.waits_for_trainer:
        return ""
    return (f", waited {stats.waits_for_trainer} x for the trainer's next version "
            f"({stats.waited_for_trainer_s:.1f} s)")


def _training(node) -> str:
    training = getattr(node, "training", None) if getattr(node, "train", False) else None
    if training is None:
        return ""
    return (f"; {training.transitions_published} transitions published, "
            f"{training.transitions_lost} lost, policy version {training.version}")


def _auth(node) -> str:
    auth = getattr(node, "auth", None)
    return auth.report() if auth is not None else ""


def _stepping(stats) -> str:
    """' in 12.3 s (16.3 steps/s; observations -> commands p50 .. ms, p99 .. ms)'."""
    started, finished = getattr(stats, "run_started", None), getattr(stats, "run_finished", None)
    if started is None or not stats.step_wall_s:
        return ""
    import numpy as np

    run_s = (finished if finished is not None else time.monotonic()) - started
    p50, p99 = 1e3 * np.percentile(stats.step_wall_s, [50, 99])
    rate = stats.steps / run_s if run_s > 0 else float("nan")
    return (f" in {run_s:.3f} s ({rate:.2f} steps/s; observations -> commands p50 {p50:.2f} ms, "
            f"p99 {p99:.2f} ms)")


def _window(stats) -> str:
    """The stepping window in time.monotonic() seconds (system-wide: `hrmr bench ros` reads
    the CPU time of every process over it)."""
    started, finished = getattr(stats, "run_started", None), getattr(stats, "run_finished", None)
    if started is None or finished is None:
        return ""
    return f" [monotonic {started:.3f}..{finished:.3f}]"


if __name__ == "__main__":
    exit_process(main())
