"""The end of every node process: destroy the node and shut rclpy down, within a bound.

Why bounded: once a process has printed its report it owes the run nothing, but a robot node
that had printed its report hung once in its participant deletion (one full `make test`),
while every peer of the run was being deleted too; the launcher's stop deadline then killed
it and failed the run.  The simulator, robots, trainer, recorder and Foxglove view all end
through `bounded_teardown`, so none of them can hang a finished run that way.  Its bound is
kept twice: by a Python wait that ends the process, and by faulthandler's C watchdog for when
that wait cannot wake (a robot outlived it once, under load).
"""

from __future__ import annotations

import faulthandler
import os
import sys
import threading

TEARDOWN_S = 5.0
"""how long a finished process waits for its ROS teardown before it exits anyway"""
WATCHDOG_GRACE_S = 1.5
"""beyond TEARDOWN_S, when faulthandler's watchdog ends a process whose teardown wait never
returned: still within the launcher's 10 s stop deadline"""


def bounded_teardown(name: str, node, timeout_s: float | None = None,
                     executor=None) -> None:
    """`executor.shutdown()` (when given), `node.destroy_node()` then `rclpy.try_shutdown()`;
    if they take longer than `timeout_s` (default TEARDOWN_S), say so on stderr and exit the
    process with status 0."""
    limit = TEARDOWN_S if timeout_s is None else timeout_s
    done = threading.Event()
    # A bound that needs no Python thread to run: a robot that had printed its report was
    # still there 10 s after SIGINT (README multihost example, CI under load), past this
    # function's own os._exit, so its main thread never woke from the wait below (a C call
    # of the teardown holding the GIL, say).  faulthandler's watchdog is a C thread: it
    # writes every thread's traceback to the log, for the next time, and ends the process.
    faulthandler.dump_traceback_later(limit + WATCHDOG_GRACE_S, exit=True)

    def work() -> None:
        import rclpy

        try:
            if executor is not None:
                executor.shutdown(timeout_sec=limit)
            node.destroy_node()
            rclpy.try_shutdown()
        finally:
            done.set()

    threading.Thread(target=work, name="ros-teardown", daemon=True).start()
    if not done.wait(limit):
        print(f"{name}: ROS teardown did not finish within {limit:g} s; exiting without it",
              file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(0)
    faulthandler.cancel_dump_traceback_later()


def exit_process(code: int) -> None:
    """Flush and end the process now, without the interpreter's finalisation.

    Why: a node process has printed its report and torn its node down by then, and owes the
    run nothing more; yet a robot process once stayed alive more than 5 s after a teardown
    that had finished (its report printed, no teardown message): the garbage collection of
    rclpy's and Fast DDS's objects at interpreter exit is the one step left that nothing
    bounds, and the launcher's 10 s stop deadline then killed it and failed the run
    (`tests/test_trainer_node.py::test_groups_feed_one_trainer`, once in 4 full runs)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
