"""Which frame each tick takes: the newest one captured in the tick's period, read late if need be.

Ticks are due on the recorder's monotonic schedule; frames carry their capture time (host wall clock).
:class:`FrameSampler` keeps the ticks that wait for their frame and the frames read from the sensor
(:meth:`hardware.sensor.TactileSensor.read_since`: every frame since the last one seen, from the
capture process's shared-memory ring or an in-process sensor's history), and closes a tick once its
frame is known: a frame captured after its period has arrived (a sensor delivers in capture order) or
it waited ``max_frame_age_ms``. A tick that closes without a frame is lost to the sensor (nothing was
captured in its period) or, when the frame indices show frames overwritten before they were read, to
the recorder. So a tick thread that runs late loses nothing while the frames are still held.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from hardware.errors import HardwareError
from hardware.sensor import TactileFrame, TactileSensor
from unit_collect.app.recorder.config import RecorderConfig

log = logging.getLogger(__name__)

LossCause = Literal["sensor", "recorder"]
_RESTART_CHECK_S = 1.0  # no new frame this long: check whether the sensor's frame indices restarted


@dataclass
class _Tick:
    due_wall: float
    recording: bool


@dataclass(frozen=True)
class ClosedTick:
    """A tick whose frame is known: ``frame``, or ``None`` and the ``cause`` of the loss."""

    frame: TactileFrame | None
    recording: bool
    cause: LossCause | None = None


class FrameSampler:
    """The open ticks and the frames read from ``sensor`` (tick thread only; see the module doc)."""

    def __init__(
        self, sensor: TactileSensor, config: RecorderConfig, wall_clock: Callable[[], float]
    ) -> None:
        self.sensor = sensor
        self.period_s = 1.0 / config.rate_hz
        self.max_age_s = config.max_frame_age_ms / 1000.0
        self._wall = wall_clock
        self._open: collections.deque[_Tick] = collections.deque()
        self._frames: collections.deque[TactileFrame] = collections.deque()  # read, not yet given to a tick
        self._gaps: collections.deque[tuple[float, float]] = collections.deque(maxlen=64)
        self._seen_index = -1  # newest frame index read from the sensor
        self._seen_ts = -math.inf  # its capture time
        self._seen_mono = time.monotonic()  # when a new frame last arrived

    def add_ticks(self, dues_wall: list[float], recording: int) -> None:
        """Open ticks due at ``dues_wall`` (host clock); the first ``recording`` belong to the episode."""
        self._open.extend(_Tick(due, i < recording) for i, due in enumerate(dues_wall))

    @property
    def recording_open(self) -> bool:
        """Whether a tick of the episode still waits for its frame."""
        return any(t.recording for t in self._open)

    def poll(self) -> int:
        """Read the frames captured since the last poll; their number. Raises the sensor's errors
        (``DeviceDisconnected`` when it is gone)."""
        frames = self.sensor.read_since(self._seen_index)
        if not frames:
            self._check_index_restart()
            return 0
        if self._seen_index >= 0 and frames[0].index > self._seen_index + 1:
            lost = frames[0].index - self._seen_index - 1
            log.warning("%d frames were overwritten before the recorder read them (a starved host?)", lost)
            self._gaps.append((self._seen_ts, float(frames[0].timestamp)))
        self._frames.extend(frames)
        self._seen_index = int(frames[-1].index)
        self._seen_ts = float(frames[-1].timestamp)
        self._seen_mono = time.monotonic()
        return len(frames)

    def close(self, *, force: bool = False) -> list[ClosedTick]:
        """Close every tick whose frame is known (``force``: also every tick up to the episode's last)."""
        limit = self._wall() - self.max_age_s
        if force:
            limit = max([limit, *(t.due_wall for t in self._open if t.recording)])
        closed = []
        while self._open:
            tick = self._open[0]
            if self._seen_ts <= tick.due_wall and tick.due_wall > limit:
                break
            self._open.popleft()
            taken: TactileFrame | None = None
            while self._frames and self._frames[0].timestamp <= tick.due_wall:
                frame = self._frames.popleft()
                if frame.timestamp > tick.due_wall - self.period_s:
                    taken = frame  # the newest frame of the tick's period
            if taken is not None:
                closed.append(ClosedTick(taken, tick.recording))
            else:
                start = tick.due_wall - self.period_s
                overrun = any(before < tick.due_wall and after > start for before, after in self._gaps)
                closed.append(ClosedTick(None, tick.recording, "recorder" if overrun else "sensor"))
        return closed

    def _check_index_restart(self) -> None:
        """A sensor connected again counts its frames from 0: follow it instead of waiting for an index
        that never comes."""
        if time.monotonic() - self._seen_mono < _RESTART_CHECK_S:
            return
        self._seen_mono = time.monotonic()
        try:
            latest = self.sensor.read_latest(1e3 * self.max_age_s)
        except HardwareError:
            return
        if latest.index < self._seen_index:
            log.info("the sensor's frame numbers restarted (reconnected): following them")
            self._seen_index, self._seen_ts = -1, -math.inf


def first_tick(
    sensor: TactileSensor,
    config: RecorderConfig,
    wall_clock: Callable[[], float],
    closing: Callable[[], bool],
) -> float:
    """Monotonic time of tick 0. When the sensor's nominal rate is a multiple of ours (the simulator,
    a replayed video), ticks fall half a sensor period after its frames: jitter on either side then
    never makes a tick take the same frame twice or skip one. Otherwise any phase is as good."""
    now = time.monotonic()
    fps = sensor.info.rate_hz
    ratio = fps / config.rate_hz if fps else 0.0
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-3:
        return now
    deadline = now + 2.0
    while time.monotonic() < deadline and not closing():
        try:
            frame = sensor.read_latest(config.max_frame_age_ms)
        except HardwareError:
            time.sleep(0.02)
            continue
        mid = frame.timestamp + 0.5 / fps - wall_clock() + time.monotonic()  # wall -> monotonic
        return mid - math.ceil((mid - time.monotonic()) * config.rate_hz) / config.rate_hz
    return time.monotonic()


class ClockWatch:
    """Notices a wall-clock step (NTP, a user): wall minus monotonic time changing by over ``jump_s``."""

    def __init__(self, wall_clock: Callable[[], float], jump_s: float) -> None:
        self._wall = wall_clock
        self.jump_s = jump_s
        self.base = wall_clock() - time.monotonic()  # wall minus monotonic (s)

    def check(self, now: float) -> float | None:
        """The step (s) since the last check at monotonic ``now``, ``None`` when within ``jump_s``."""
        base, self.base = self.base, self._wall() - now
        step = self.base - base
        return step if abs(step) > self.jump_s else None
