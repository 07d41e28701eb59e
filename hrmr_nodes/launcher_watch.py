"""A node process the launcher started stops by itself once the launcher is gone.

The launcher gives each child its own session, so that a terminal's Ctrl-C reaches only the
launcher, which then stops the children in order.  The cost: a launcher killed outright
(SIGKILL, a test's timeout) signals nobody, and its robots once ran on for an hour.  So the
launcher names itself in every child's environment (`LAUNCHER_PID_ENV`), and each node's
spin loop asks, at most once a second, whether its parent is still that process; once it is
re-parented, the node says so and stops as on SIGTERM.  A node started any other way (no
such variable) is not watched.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

LAUNCHER_PID_ENV = "HRMR_LAUNCHER_PID"


def launcher_watch(name: str, stop: list, period_s: float = 1.0) -> Callable[[], None]:
    """A check to call from a wait or spin loop: appends to `stop` once the launcher that
    started this process is gone.  A no-op where no launcher started it."""
    launcher = os.environ.get(LAUNCHER_PID_ENV, "")
    if not launcher.isdigit() or int(launcher) != os.getppid():
        return lambda: None  # not started by a launcher (or by one that is already gone)
    next_check = [time.monotonic() + period_s]

    def check() -> None:
        now = time.monotonic()
        if now < next_check[0] or stop:
            return
        next_check[0] = now + period_s
        if os.getppid() != int(launcher):
            print(f"{name}: the launcher (pid {launcher}) is gone; stopping", flush=True)
            stop.append(1)

    return check
