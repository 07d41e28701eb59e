"""The end of every node process: destroy the node and shut rclpy down, within a bound.

Why bounded: once a process has printed its report it owes the run nothing, but a robot node
that had printed its report hung once in its participant deletion (one full `make test`),
while every peer of the run was being deleted too; the launcher's stop deadline then killed
it and failed the run.  The simulator, robots, trainer, recorder and Foxglove view all end
through `bounded_teardown`, so none of them can hang a finished run that way.
"""

from __future__ import annotations

import os
import sys
import threading

TEARDOWN_S = 5.0
"""how long a finished process waits for its ROS teardown before it exits anyway"""


def bounded_teardown(name: str, node, timeout_s: float | None = None) -> None:
    """`node.destroy_node()` then `rclpy.try_shutdown()`; if they take longer than
    `timeout_s` (default TEARDOWN_S), say so on stderr and exit the process with status 0."""
    limit = TEARDOWN_S if timeout_s is None else timeout_s
    done = threading.Event()

    def work() -> None:
        import rclpy

        try:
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
