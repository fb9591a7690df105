"""The one-writer lock: an ``fcntl.flock`` on ``<dataset>/.unit_collect.lock``.

The kernel drops a flock when its holder dies (even by SIGKILL), so a stale lock never blocks the
next writer. The holder writes its pid, host, command and start time into the file so that a second
writer's error names who holds the store. Readers never take the lock.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import sys
import time
from pathlib import Path

from unit_collect.core.store.errors import StoreLockedError

logger = logging.getLogger(__name__)

LOCK_NAME = ".unit_collect.lock"


class WriterLock:
    """An exclusive, non-blocking writer lock held until :meth:`release` or process exit.

    ``name`` and ``advice`` let other one-writer folders (a training run directory) use the same lock
    with their own file name and their own words for what to do instead."""

    def __init__(
        self,
        dataset_dir: Path,
        *,
        name: str = LOCK_NAME,
        advice: str = "Close that writer, or open the store with mode='r' to read.",
    ):
        self.path = Path(dataset_dir) / name
        self.advice = advice
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """True while this object holds the lock."""
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock or raise :class:`StoreLockedError` naming the current holder."""
        if self._fd is not None:
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._describe_holder(fd)
            os.close(fd)
            raise StoreLockedError(
                f"{self.path.parent} is being written by another process ({holder}); "
                f"only one writer at a time. {self.advice}"
            ) from None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": " ".join(sys.argv)[:200],
            "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd
        logger.debug("writer lock %s taken by pid %d", self.path, info["pid"])

    def release(self) -> None:
        """Drop the lock (safe to call twice)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    @staticmethod
    def _describe_holder(fd: int) -> str:
        try:
            info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        except (OSError, ValueError):
            info = {}
        if not info:
            return "holder unknown"
        return f"pid {info.get('pid')} on {info.get('host')} since {info.get('since')}: {info.get('command')}"
