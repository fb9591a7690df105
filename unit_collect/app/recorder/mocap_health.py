"""The mocap side of the recorder: pose buffers, the raw stream queue and the stream's health.

:meth:`MocapMonitor.on_mocap` is the mocap source's listener: it runs on the source's receive thread,
only fills the pose buffers and a bounded raw queue, and never raises or blocks long. The tick thread
asks it whether a frame's time is bracketed yet (:meth:`ready`), for the aligned pose (:meth:`align`),
and for the faults of the running episode (:meth:`episode_faults`); :meth:`health` feeds the status.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from hardware.mocap import MocapFrame
from hardware.sensor import TactileFrame
from unit_collect.app.recorder.config import MocapState, RecorderConfig
from unit_collect.core.sync import PoseBuffer, align_pose

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MocapHealth:
    """The mocap part of the health line."""

    state: MocapState
    latency_ms: float | None
    restarts: int
    tracking: dict[str, bool]


class MocapMonitor:
    """Pose buffers and health of one mocap stream for the rigid bodies of ``config`` (thread-safe)."""

    def __init__(self, config: RecorderConfig, *, enabled: bool) -> None:
        self.config = config
        self.enabled = enabled  # False: the rig has no mocap source
        self.bodies: tuple[str, ...] = tuple(b for b in (config.sensor_body, config.object_body) if b)
        self.buffers = {b: PoseBuffer(b, horizon_s=config.buffer_s) for b in self.bodies}
        self._raw: collections.deque[MocapFrame] = collections.deque(maxlen=int(config.buffer_s * 400))
        self._lock = threading.Lock()  # never held while calling out
        self._latency: collections.deque[float] = collections.deque(maxlen=400)
        self._last_mono: float | None = None
        self._last_frame: int | None = None
        self._restarts = 0
        self._tracked: dict[str, bool] = dict.fromkeys(self.bodies, False)

    # --- the receive thread -------------------------------------------------------------------------
    def on_mocap(self, frame: MocapFrame) -> None:
        """Mocap listener: fill the pose buffers and the raw queue. Never raises, never blocks long."""
        try:
            now = time.monotonic()
            number = int(frame.frame_number)
            with self._lock:
                if self._last_frame is not None and number < self._last_frame:
                    self._restarts += 1
                    log.warning(
                        "mocap frame numbers restarted (%d after %d): server restarted?",
                        number,
                        self._last_frame,
                    )
                self._last_frame = number
                self._last_mono = now
                self._latency.append(float(frame.t_received) - float(frame.t_exposure))
                for body in self.bodies:
                    sample = frame.bodies.get(body)
                    self._tracked[body] = bool(sample is not None and sample.valid)
            for body in self.bodies:
                sample = frame.bodies.get(body)
                if sample is not None:
                    self.buffers[body].add(float(frame.t_exposure), sample.pose, bool(sample.valid))
            self._raw.append(frame)
        except Exception:
            log.exception("bad mocap frame ignored")

    # --- the tick thread ----------------------------------------------------------------------------
    @property
    def restarts(self) -> int:
        """Frame-number restarts seen since the recorder connected."""
        with self._lock:
            return self._restarts

    def state(self, now: float) -> MocapState:
        """``none`` (no source), ``waiting`` (no frame yet), ``silent`` or ``ok`` at monotonic ``now``."""
        with self._lock:
            return self._state(now)

    def _state(self, now: float) -> MocapState:
        if not self.enabled:
            return "none"
        if self._last_mono is None:
            return "waiting"
        return "silent" if now - self._last_mono > self.config.mocap_silent_s else "ok"

    def health(self, now: float) -> MocapHealth:
        """State, median latency of the last 400 frames, restarts and tracking, at monotonic ``now``."""
        with self._lock:
            latency = 1e3 * float(np.median(self._latency)) if self._latency else None
            tracking = dict(self._tracked) if self.enabled else {}
            return MocapHealth(self._state(now), latency, self._restarts, tracking)

    def episode_faults(self, now: float, episode_s: float) -> str | None:
        """Why the running episode's poses fail now (a note for the ``mocap_silent`` tag), or ``None``.

        "Waiting" counts as silent once the episode has run ``mocap_silent_s``: not one frame since the
        source connected (a server that answers but does not stream, multicast that does not reach us).
        """
        state = self.state(now)
        if state == "silent":
            return f"no mocap frame for over {self.config.mocap_silent_s} s"
        if state == "waiting" and episode_s > self.config.mocap_silent_s:
            return "no mocap frame at all since the mocap source connected"
        return None

    def covers(self, since_wall: float) -> bool:
        """Whether every body's buffer reaches back to host time ``since_wall`` (a just-connected stream
        does not yet)."""
        return all((span := b.span()) is not None and span[0] <= since_wall for b in self.buffers.values())

    def ready(self, t: float) -> bool:
        """Whether every body has a mocap sample past frame time ``t``, so that ``t`` is bracketed."""
        tq = t + self.config.latency_offset_s
        for buf in self.buffers.values():
            latest = buf.latest()
            if latest is None or latest.t < tq:
                return False
        return True

    def align(self, t: float) -> tuple[np.ndarray, bool]:
        """The pose at frame time ``t`` (``T_sensor_object``, or the object's world pose in single-body
        mode) and whether it is valid (see :func:`unit_collect.core.sync.align_pose`)."""
        cfg = self.config
        return align_pose(
            t,
            self.buffers[cfg.sensor_body] if cfg.sensor_body else None,
            self.buffers[cfg.object_body],
            max_gap_s=cfg.max_gap_s,
            latency_offset_s=cfg.latency_offset_s,
        )

    def take_raw(self) -> list[MocapFrame]:
        """The mocap frames received since the last call (oldest first)."""
        out = []
        while self._raw:
            out.append(self._raw.popleft())
        return out

    def trim_raw(self, before_wall: float) -> None:
        """Forget queued raw frames exposed before ``before_wall`` (kept: a little history before an
        episode's first frame, whose pose is interpolated from it)."""
        while self._raw and float(self._raw[0].t_exposure) < before_wall:
            self._raw.popleft()


class PoseAligner:
    """Frames waiting for their poses: the mocap sample after a frame's capture time has usually not
    arrived when the frame is taken, so it waits until every body has one, or ``align_wait_s`` after it
    was taken (not after it was captured: frames taken late after a stall of this process get their
    wait too, while the mocap receive thread catches up on the packets that queued meanwhile)."""

    def __init__(self, monitor: MocapMonitor) -> None:
        self.monitor = monitor
        self._pending: collections.deque[tuple[TactileFrame, bool, float]] = collections.deque()

    def push(self, frame: TactileFrame, recording: bool) -> None:
        """Queue ``frame`` (``recording``: it belongs to the episode)."""
        self._pending.append((frame, recording, time.monotonic()))

    def pop_ready(
        self, *, force: bool = False, wait_s: float = 0.0
    ) -> Iterator[tuple[TactileFrame, bool, np.ndarray | None, bool]]:
        """``(frame, recording, pose, valid)`` of the queued frames, oldest first, whose poses are known
        or waited out; ``force``: every frame, waiting at most ``wait_s`` for their samples. ``pose`` is
        ``None`` without a mocap source."""
        deadline = time.monotonic() + wait_s
        align_wait = self.monitor.config.align_wait_s
        while self._pending:
            frame, recording, taken = self._pending[0]
            t = float(frame.timestamp)
            if self.monitor.enabled and not self.monitor.ready(t):
                waited_out = time.monotonic() - taken > align_wait
                if not (waited_out or (force and time.monotonic() >= deadline)):
                    if force:
                        time.sleep(0.005)
                        continue
                    return
            self._pending.popleft()
            pose, valid = self.monitor.align(t) if self.monitor.enabled else (None, False)
            yield frame, recording, pose, valid
