"""The recorder's helper threads: one per frame listener, one that feeds the store.

Neither ever makes a tick wait: a listener that falls behind misses frames (its mailbox keeps the newest
few), and the disk writer takes rows from a queue, so compression and flushes happen off the tick thread.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
from typing import Any

from hardware.priority import raise_thread_priority
from unit_collect.app.recorder.config import FrameListener, LiveFrame
from unit_collect.core.store import EpisodeWriter, FrameError

log = logging.getLogger(__name__)


class ListenerThread:
    """Runs one frame listener on its own thread with a small mailbox: when the listener falls
    behind, the oldest waiting frames are dropped (counted in ``missed``), never the recording."""

    MAILBOX = 4

    def __init__(self, fn: FrameListener) -> None:
        self.fn = fn
        self.missed = 0
        self._box: collections.deque[LiveFrame] = collections.deque()
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"frame-listener-{fn!r}", daemon=True)
        self._thread.start()

    def offer(self, frame: LiveFrame) -> None:
        """Hand ``frame`` over without waiting (the oldest waiting frame goes when the mailbox is full)."""
        with self._cond:
            if len(self._box) >= self.MAILBOX:
                self._box.popleft()
                self.missed += 1
            self._box.append(frame)
            self._cond.notify()

    def close(self) -> None:
        """Stop the thread after the frame it is handling (waiting frames are dropped)."""
        with self._cond:
            self._closed = True
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._box and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                frame = self._box.popleft()
            try:
                self.fn(frame)
            except Exception:
                log.exception("frame listener %r failed", self.fn)


class DiskWriter:
    """Feeds the store's episode writer from a queue on its own thread, so a slow disk (a flush, a
    compression burst) never delays a tick. Only this thread touches the writer until :meth:`finish`.

    ``rejected`` counts frames the store refused (a bad frame from a device: skipped, the episode goes
    on; ``raw_rejected`` the same for raw samples); ``error`` is set when writing failed for good (disk
    full: the store rolled the episode back).
    """

    def __init__(self, writer: EpisodeWriter) -> None:
        self.writer = writer
        self.error: BaseException | None = None
        self.rejected = 0
        self.raw_rejected = 0
        self._queue: queue.SimpleQueue[tuple[str, Any] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    def append(self, row: dict[str, Any]) -> None:
        """Queue one frame (a row of every per-frame key)."""
        self._queue.put(("", row))

    def append_raw(self, stream: str, sample: dict[str, Any]) -> None:
        """Queue one sample of raw ``stream``."""
        self._queue.put((stream, sample))

    def finish(self) -> None:
        """Wait until everything queued is handed to the writer."""
        self._queue.put(None)
        self._thread.join()

    def _run(self) -> None:
        raise_thread_priority()  # the writer keeps up with the ticks (hardware.priority)
        while (item := self._queue.get()) is not None:
            if self.error is not None:
                continue  # the episode is lost; drain the queue so finish() returns
            stream, data = item
            try:
                if stream:
                    self.writer.append_raw(stream, data)
                else:
                    self.writer.append(data)
            except FrameError as e:  # a bad frame from a device: skip it, keep the episode
                if stream:
                    self.raw_rejected += 1
                else:
                    self.rejected += 1
                log.warning("not written: %s", e)
            except Exception as e:  # disk full, I/O error: the store has rolled the episode back
                self.error = e
                log.error("writing the episode failed: %s", e)
