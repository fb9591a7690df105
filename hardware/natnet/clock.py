"""Server ticks -> this host's clock, so a pose is stamped with when the cameras saw it.

Every NatNet 3.0+ frame carries three ticks of Motive's high-resolution clock (frequency in the server
info): camera mid-exposure, data received (from the cameras) and transmit. For each packet,
``t_received - transmit / f`` is the clock offset plus the network delay, which is never negative; its
minimum over a sliding window is the best estimate of the offset (the packet that was delayed least).
A window rather than an all-time minimum lets the estimate follow the drift between the two crystals
(tens of ppm: with a 10 s window the lag is at most a few tenths of a millisecond).

Clock jumps (NTP stepping this host's clock, Motive restarting its clock) are detected and the window
restarts: a sample far below the minimum is taken at once; samples far above it must persist for
``confirm_s`` of receive time (and ``confirm`` packets), unless the server's transmit ticks went back
(Motive restarted its clock: its own evidence, taken at once). Where receive times are read after the
fact (no kernel arrival stamp: the client uses ``SO_TIMESTAMPNS`` on Linux), a stalled reader gets its
backlog in one burst, every packet late and all received within milliseconds: a count of late packets
alone would take that for a jump, a span of receive time does not.
"""

from __future__ import annotations

import logging
import time
from collections import deque

logger = logging.getLogger(__name__)


class ClockSync:
    """Sliding-window minimum estimate of ``host time - server time``, in seconds."""

    def __init__(
        self,
        frequency_hz: int,
        *,
        window_s: float = 10.0,
        jump_s: float = 0.25,
        confirm: int = 12,
        confirm_s: float = 1.0,
    ) -> None:
        if frequency_hz <= 0:
            raise ValueError(f"clock frequency must be positive, got {frequency_hz}")
        self.frequency_hz = int(frequency_hz)
        self.window_s = window_s
        self.jump_s = jump_s
        self.confirm = confirm
        self.confirm_s = confirm_s
        self.resets = 0
        self.samples = 0  # packets observed since the last (re)start of the estimate
        self._window: deque[tuple[float, float]] = deque()  # (monotonic s, offset s), offsets increasing
        self._above = 0  # consecutive samples far above the minimum
        self._above_since = 0.0  # receive time of the first of them
        self._last_transmit = 0  # transmit ticks of the last sample taken

    @property
    def offset_s(self) -> float | None:
        """The current offset (host epoch seconds minus server seconds), ``None`` before any sample."""
        return self._window[0][1] if self._window else None

    def seconds(self, ticks: int) -> float:
        """Server ticks as server seconds."""
        return ticks / self.frequency_hz

    def observe(self, transmit_ticks: int, t_received: float, now_mono: float | None = None) -> None:
        """Feed one packet: its transmit ticks and the host epoch time it was received."""
        now = time.monotonic() if now_mono is None else now_mono
        sample = t_received - transmit_ticks / self.frequency_hz
        current = self.offset_s
        if current is not None:
            if sample < current - self.jump_s:
                self._restart(f"offset fell by {current - sample:.3f} s")
            elif sample > current + self.jump_s and transmit_ticks < self._last_transmit:
                self._restart("the server's clock went back")  # Motive restarted: its own evidence
            elif sample > current + self.jump_s:
                self._above += 1
                if self._above == 1:
                    self._above_since = t_received
                if self._above < self.confirm or t_received - self._above_since < self.confirm_s:
                    return  # late packets, or the start of a jump: wait until it persists
                self._restart(f"offset rose by {sample - current:.3f} s")
            else:
                self._above = 0
        self.samples += 1
        self._last_transmit = transmit_ticks
        while self._window and self._window[-1][1] >= sample:
            self._window.pop()
        self._window.append((now, sample))
        while now - self._window[0][0] > self.window_s and len(self._window) > 1:
            self._window.popleft()

    def to_host(self, ticks: int) -> float:
        """Server ticks as host epoch seconds; raises ``RuntimeError`` before the first sample."""
        offset = self.offset_s
        if offset is None:
            raise RuntimeError("no packet observed yet: the clock offset is unknown")
        return ticks / self.frequency_hz + offset

    def reset(self, frequency_hz: int | None = None) -> None:
        """Forget the estimate (a new server or a restarted Motive), optionally with a new frequency."""
        if frequency_hz is not None:
            if frequency_hz <= 0:
                raise ValueError(f"clock frequency must be positive, got {frequency_hz}")
            self.frequency_hz = int(frequency_hz)
        self._window.clear()
        self._above = 0
        self._last_transmit = 0
        self.samples = 0

    def _restart(self, why: str) -> None:
        logger.warning("clock jump: %s; restarting the clock-offset estimate", why)
        self.resets += 1
        self._window.clear()
        self._above = 0
        self.samples = 0
