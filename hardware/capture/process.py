"""A sensor that captures in a process of its own and hands frames over through a shared-memory ring.

``ProcessSensor("sim:usb_plug", scenario_config=...)`` is a :class:`~hardware.sensor.TactileSensor` like
any other (``connect / disconnect / is_connected / read / async_read / read_latest / read_since /
info``), but the camera decode, or the simulator's rendering, runs in a spawned process
(:mod:`hardware.capture.worker`) that writes each frame into a :class:`~hardware.capture.ring.FrameRing`.
Reads copy frames out of the ring without waiting on that process or on a thread of this one, so a
busy web server, a 3D view or a training job in this process cannot stall the capture, and a tick
that runs late still finds the frames it missed (the ring holds ``ring_s`` seconds of them).

Faults: the process exiting (killed, crashed, or its sensor gave up) makes every read raise
``DeviceDisconnected`` with the reason, at once; a process that stops beating its heartbeat for
``hang_s`` is killed and reported the same way. The process ends when this one disconnects, exits or
is killed (see the worker), so it never outlives the recorder.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from hardware.capture.child import await_message, start_child, stop_child
from hardware.capture.ring import FrameRing
from hardware.errors import DeviceDisconnected, ReadTimeout
from hardware.priority import device_nice
from hardware.sensor import SensorInfo, SensorStats, TactileFrame, TactileSensor, open_sensor

log = logging.getLogger(__name__)

_POLL_S = 0.005  # how often read() looks for a new frame


class ProcessSensor(TactileSensor):
    """``spec`` opened with ``options`` in a capture process (see the module docstring).

    ``options`` must pickle (they cross into the process). ``ring_s`` is how many seconds of frames the
    ring holds at the sensor's nominal rate (at least 16 frames); ``start_timeout_s`` bounds the start
    (the simulator compiles its renderer first: seconds, a minute on a loaded machine); ``nice`` is the
    CPU niceness the process asks for (``None``: :func:`hardware.priority.device_nice`).
    """

    def __init__(
        self,
        spec: str,
        *,
        ring_s: float = 5.0,
        start_timeout_s: float = 180.0,
        hang_s: float = 10.0,
        nice: int | None = None,
        **options: Any,
    ) -> None:
        super().__init__(reconnect_attempts=0)
        self.spec = spec
        self.options = options
        self.ring_s = ring_s
        self.start_timeout_s = start_timeout_s
        self.hang_s = hang_s
        self.nice = device_nice() if nice is None else nice
        self._probe = open_sensor(spec, **options)  # checks spec and options here; its info until connected
        self._ring: FrameRing | None = None
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._lock = threading.Lock()
        self._state: dict[str, Any] | None = None  # the process's info and stats, as last published
        self._state_version = 0
        self._failure: DeviceDisconnected | None = None

    @property
    def pid(self) -> int | None:
        """The capture process's pid while it runs."""
        return self._proc.pid if self._proc is not None else None

    @property
    def niceness(self) -> int | None:
        """The CPU niceness the capture process runs at (``None`` before it started)."""
        state = self._read_state()
        return state.get("nice") if state else None

    # --- TactileSensor ------------------------------------------------------------------------------
    @property
    def info(self) -> SensorInfo:
        """The sensor's info as the capture process reads it back (before connecting: as configured)."""
        state = self._read_state()
        return SensorInfo.model_validate(state["info"]) if state else self._probe.info

    @property
    def is_connected(self) -> bool:
        return self._ring is not None and self._failed() is None

    def connect(self) -> None:
        """Start the capture process and wait until its sensor is connected; raises the sensor's own
        connect error (``DeviceNotFound`` ...) when it cannot be."""
        if self._ring is not None:
            return
        self._open()
        log.info("connected %s in capture process %d", self.spec, self.pid)

    def disconnect(self) -> None:
        """Stop the capture process (its sensor disconnects) and free the ring; safe to call twice."""
        self._close()

    def read(self, timeout_ms: float = 1000.0) -> TactileFrame:
        """The next frame not yet returned by ``read`` (blocks up to ``timeout_ms``)."""
        deadline = time.monotonic() + timeout_ms / 1000.0
        while True:
            frame = self._grab_nowait()
            if frame is not None:
                return frame
            if time.monotonic() >= deadline:
                raise ReadTimeout(
                    f"{self.spec}: no new frame within {timeout_ms:.0f} ms; is the sensor streaming?"
                )
            time.sleep(_POLL_S)

    def read_latest(self, max_age_ms: float = 500.0) -> TactileFrame:
        """The newest frame without waiting; ``ReadTimeout`` if none is younger than ``max_age_ms``."""
        frame = self._ring_or_raise().latest()
        if frame is None:
            raise ReadTimeout(f"{self.spec}: no frame captured yet")
        age_ms = (time.time() - frame.timestamp) * 1000.0
        if age_ms > max_age_ms:
            raise ReadTimeout(f"{self.spec}: newest frame is {age_ms:.0f} ms old (limit {max_age_ms:.0f} ms)")
        return frame

    def read_since(self, after_index: int) -> list[TactileFrame]:
        """Every frame still in the ring after frame ``after_index`` (oldest first, no wait)."""
        return self._ring_or_raise().since(after_index)

    def stats(self) -> SensorStats:
        """The capture process's counters (frames, measured rate, reconnects, errors)."""
        state = self._read_state()
        stats = SensorStats.model_validate(state["stats"]) if state else SensorStats()
        ring = self._ring
        latest = ring.latest() if ring is not None else None
        if latest is not None:
            stats.frames = max(stats.frames, ring.count)  # type: ignore[union-attr]
            stats.last_frame_age_s = time.time() - latest.timestamp
        return stats

    # --- the capture process ------------------------------------------------------------------------
    def _open(self) -> None:
        rate = self._probe.info.rate_hz or 30.0
        ring = FrameRing.create(max(16, math.ceil(self.ring_s * rate)))
        try:
            proc, conn = start_child("hardware.capture.worker")
        except BaseException:
            ring.unlink()
            ring.close()
            raise
        try:
            conn.send((self.spec, self.options, str(ring.path), os.getpid(), self.nice))
            state = await_message(proc, conn, f"{self.spec} (capture)", self.start_timeout_s)
        except BaseException:
            stop_child(proc, conn)
            ring.unlink()
            ring.close()
            raise
        ring.unlink()
        with self._lock:
            self._ring, self._proc, self._conn = ring, proc, conn
            self._state, self._failure = state, None
            self._last_read_index = -1

    def _close(self) -> None:
        with self._lock:
            ring, proc, conn = self._ring, self._proc, self._conn
            self._ring = self._proc = self._conn = None
            self._state = None
        if proc is not None:
            stop_child(proc, conn)
        if ring is not None:
            ring.close()

    def _grab(self) -> TactileFrame:
        """The next frame for :meth:`read` (never called by a capture thread: this class has none)."""
        return self.read()

    def _grab_nowait(self) -> TactileFrame | None:
        frames = self._ring_or_raise().since(self._last_read_index)
        if not frames:
            return None
        frame = frames[-1]
        self._last_read_index = frame.index
        return frame

    def _ring_or_raise(self) -> FrameRing:
        ring = self._ring
        if ring is None:
            raise DeviceDisconnected(f"{self.spec}: not connected")
        failure = self._failed()
        if failure is not None:
            raise failure
        return ring

    def _failed(self) -> DeviceDisconnected | None:
        """Why the capture process is gone (exited, or hung and killed), or ``None`` while it runs."""
        if self._failure is not None:
            return self._failure
        proc, ring = self._proc, self._ring
        if proc is None or ring is None:
            return None
        why = None
        if proc.poll() is not None:
            why = ring.error or f"the capture process exited (code {proc.returncode})"
        elif ring.heartbeat and time.time() - ring.heartbeat > self.hang_s:
            why = f"the capture process stopped responding for over {self.hang_s:g} s (killed)"
            proc.kill()
        if why is None:
            return None
        self._failure = DeviceDisconnected(
            f"{self.spec}: {why}; check the device and run `unit-collect devices`"
        )
        log.error("%s", self._failure)
        return self._failure

    def _read_state(self) -> dict[str, Any] | None:
        ring = self._ring
        if ring is None:
            return self._state
        try:
            version, state = ring.info()
        except (RuntimeError, ValueError):
            return self._state
        with self._lock:
            if state is not None and version != self._state_version:
                self._state, self._state_version = state, version
            return self._state
