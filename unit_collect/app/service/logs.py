"""The server's log kept readable: a warning that repeats (a NatNet "clock jump" under CPU load came 67
times in one session) is logged the first time, then at most once a minute with how many were left out.
"""

from __future__ import annotations

import logging
import threading
import time

#: Loggers whose warnings repeat while a condition lasts (the condition is on the health line anyway).
REPEATING = ("hardware.natnet.clock",)


class RepeatLimit(logging.Filter):
    """Lets a record through when its message template was not logged in the last ``period_s``; the next
    one after a quiet spell says how many were held back."""

    def __init__(self, period_s: float = 60.0, clock=time.monotonic) -> None:
        super().__init__()
        self.period_s = period_s
        self.clock = clock
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        key = f"{record.name}:{record.msg}"
        now = self.clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._held[key] = self._held.get(key, 0) + 1
                return False
            self._last[key] = now
            held = self._held.pop(key, 0)
        if held:
            record.msg = f"{record.msg} ({held} more like it in the last {self.period_s:g} s not shown)"
        return True


def limit_repeats(period_s: float = 60.0) -> None:
    """Install :class:`RepeatLimit` on the loggers of :data:`REPEATING` (idempotent)."""
    for name in REPEATING:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RepeatLimit) for f in logger.filters):
            logger.addFilter(RepeatLimit(period_s))
