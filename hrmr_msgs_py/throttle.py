"""Rate-limited warnings: one line per reason per interval, with how many were folded in.

Why: a node that warns once per held robot-step or per dropped message writes thousands of
lines a second under a fault or a flood; the log stays readable and small, and the count
still says how often it happened.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class ThrottledWarnings:
    """`warn(reason, text)` logs at most once per `interval_s` per reason; the next line that
    gets through says how many of that reason were suppressed since the last one."""

    def __init__(self, log: Callable[[str], None], interval_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.log = log
        self.interval_s = float(interval_s)
        self.clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, reason: str, text: str) -> bool:
        """Log `text` unless `reason` was logged less than `interval_s` ago; True if logged."""
        now = self.clock()
        last = self._last.get(reason)
        if last is not None and now - last < self.interval_s:
            self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
            return False
        folded = self._suppressed.pop(reason, 0)
        self._last[reason] = now
        self.log(text + (f" (and {folded} more like it in the last {now - last:.1f} s)"
                         if folded else ""))
        return True
