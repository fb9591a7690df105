"""The 10 Hz recorder: tactile frames + time-aligned mocap poses, written through the episode store.

One :class:`Recorder` owns one tactile sensor and (optionally) one mocap source. It runs a tick thread
on an absolute schedule (tick ``k`` is due at ``t0 + k / rate_hz`` on ``time.monotonic``, so it never
drifts, and a wall-clock step cannot disturb it); each tick takes the sensor's newest frame, aligns the
mocap poses to that frame's capture time (:func:`unit_collect.core.sync.align_pose`) and, while an episode
is recording, hands it to the store's live episode writer. The raw mocap stream is kept beside the
aligned data at its native rate (``append_raw``).

Threads: the mocap source calls :meth:`Recorder._on_mocap` on its receive thread, which only fills the
pose buffers and a queue; the tick thread reads, aligns and decides; a writer thread feeds the store
(compression and disk flushes never delay a tick); each frame listener (the dashboard) runs on a
thread of its own with a small mailbox, so a slow listener only misses frames, never the recording.

Frames are aligned a little after they are read: the mocap sample *after* a frame's capture time has
usually not arrived when the frame is read, so a frame waits (at most ``align_wait_s``) until every
body has a sample past its time.

Faults: a :class:`~hardware.errors.DeviceDisconnected` from the sensor ends the episode cleanly (every
frame so far is committed; the episode is tagged ``sensor_disconnected``); a silent or restarted mocap
server makes ``pose_valid`` false, shows in :meth:`Recorder.status` and tags the episode
(``mocap_silent``, ``mocap_restarted``) without ending it, since its tactile frames stay good; a
wall-clock step is detected (wall minus monotonic changes), logged and tagged ``clock_jump``.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import zarr
from pydantic import BaseModel, ConfigDict, Field, model_validator

from hardware.errors import DeviceDisconnected, HardwareError, ReadTimeout, UnknownRigidBody
from hardware.mocap import MocapFrame, MocapSource
from hardware.sensor import SensorInfo, TactileFrame, TactileSensor
from unit_collect.core.conventions import (
    DEFAULT_RATE_HZ,
    DEFAULT_TARGET_MINUTES,
    MARKER_GRID,
    POSE3D_KEY,
    POSE6D_KEY,
    POSE_VALID_KEY,
    SHEAR_KEY,
    TACTILE_KEY,
    TIMESTAMP_KEY,
    TRUE_POSE6D_KEY,
)
from unit_collect.core.store import EpisodeMeta, EpisodeStore, EpisodeWriter, FrameError
from unit_collect.core.sync import PoseBuffer, align_pose

if TYPE_CHECKING:
    from hardware.sim import Scenario

log = logging.getLogger(__name__)

RecorderState = Literal["idle", "countdown", "recording"]
MocapState = Literal["none", "waiting", "ok", "silent"]

TAG_SENSOR_DISCONNECTED = "sensor_disconnected"
TAG_CLOCK_JUMP = "clock_jump"
TAG_MOCAP_SILENT = "mocap_silent"
TAG_MOCAP_RESTARTED = "mocap_restarted"

_MOCAP_START_WAIT_S = 3.0  # longest an episode start waits for a just-connected mocap stream


class RecorderConfig(BaseModel):
    """How to record; the same model drives the CLI, the dashboard form and the episode metadata."""

    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(DEFAULT_RATE_HZ, gt=0, le=60, description="Tick rate (Hz), at most the sensor's.")
    countdown_s: float = Field(0.0, ge=0, le=60, description="Countdown before an episode starts (s).")
    max_gap_s: float = Field(0.05, gt=0, le=1, description="Longest mocap gap that is interpolated (s).")
    latency_offset_s: float = Field(
        0.0, ge=-1, le=1, description="Added to each frame time before looking up the poses (s)."
    )
    sensor_body: str | None = Field(
        "sensor", min_length=1, description="Mocap rigid body of the sensor; None: single-body mode."
    )
    object_body: str = Field("usb_plug", min_length=1, description="Mocap rigid body of the object.")
    target_minutes: float = Field(DEFAULT_TARGET_MINUTES, gt=0, description="Minutes wanted per object.")
    buffer_s: float = Field(10.0, ge=1, le=600, description="Pose history kept for alignment (s).")
    align_wait_s: float = Field(
        0.5, ge=0, le=2, description="How long a frame waits for the mocap sample after it (s)."
    )
    max_frame_age_ms: float = Field(500.0, gt=0, description="A newer frame than this is required (ms).")
    mocap_silent_s: float = Field(0.5, gt=0, description="No mocap frame for this long: 'silent' (s).")
    clock_jump_s: float = Field(0.2, gt=0, description="A wall-clock step larger than this is logged (s).")
    raw_stream: str = Field("mocap", min_length=1, description="Name of the raw mocap stream in the store.")

    @model_validator(mode="after")
    def _distinct_bodies(self) -> RecorderConfig:
        if self.sensor_body == self.object_body:
            raise ValueError(
                f"sensor_body and object_body are both {self.object_body!r}; name two rigid bodies, or set "
                "sensor_body=None for single-body mode"
            )
        return self


class RecorderStatus(BaseModel):
    """The health line: what a researcher at the rig needs to see while recording."""

    state: RecorderState
    object_name: str | None = None
    countdown_left_s: float = 0.0
    episode_frames: int = 0
    episode_s: float = 0.0
    measured_rate_hz: float = 0.0
    rate_hz: float
    dropped_frames: int = Field(0, description="Ticks of this episode that wrote no new frame.")
    late_ticks: int = Field(0, description="Ticks of this episode that ran more than half a period late.")
    pose_valid_fraction: float | None = None
    mocap: MocapState = "none"
    mocap_rate_hz: float = 0.0
    mocap_latency_ms: float | None = Field(None, description="Receive time minus exposure time (ms).")
    mocap_restarts: int = 0
    tracking: dict[str, bool] = Field(default_factory=dict, description="Body name -> tracked now.")
    disk_free_gb: float | None = None
    minutes_recorded: float = Field(0.0, description="Committed minutes for this object + current episode.")
    target_minutes: float
    clock_jumps: int = 0
    sensor_error: str | None = None
    last_episode: int | None = Field(None, description="Index of the last committed episode.")

    def line(self) -> str:
        """One line for a terminal."""
        parts = [self.state]
        if self.state == "countdown":
            parts.append(f"starts in {self.countdown_left_s:.1f}s")
        if self.state == "recording":
            parts.append(f"{self.episode_frames} frames {self.episode_s:.1f}s")
        parts.append(f"{self.measured_rate_hz:.1f}/{self.rate_hz:g} Hz")
        parts.append(f"dropped {self.dropped_frames}")
        if self.mocap == "none":
            parts.append("mocap none")
        else:
            lat = f" {self.mocap_latency_ms:.1f}ms" if self.mocap_latency_ms is not None else ""
            parts.append(f"mocap {self.mocap} {self.mocap_rate_hz:.0f}Hz{lat}")
            parts.append(" ".join(f"{k}:{'ok' if v else 'LOST'}" for k, v in self.tracking.items()))
            if self.pose_valid_fraction is not None:
                parts.append(f"valid {100 * self.pose_valid_fraction:.0f}%")
        if self.disk_free_gb is not None:
            parts.append(f"disk {self.disk_free_gb:.1f}GB")
        if self.object_name:
            parts.append(f"{self.object_name} {self.minutes_recorded:.1f}/{self.target_minutes:g} min")
        if self.clock_jumps:
            parts.append(f"clock jumps {self.clock_jumps}")
        if self.sensor_error:
            parts.append(f"SENSOR: {self.sensor_error}")
        return " | ".join(parts)


@dataclass(frozen=True)
class LiveFrame:
    """What frame listeners receive: one aligned frame (written to the store when ``recording``)."""

    image: np.ndarray
    timestamp: float
    index: int
    pose: np.ndarray | None
    pose_valid: bool
    true_pose: np.ndarray | None
    shear: np.ndarray | None
    recording: bool
    episode_frame: int | None


@dataclass(frozen=True)
class EpisodeResult:
    """How an episode ended: its store index and uuid (``None`` when not committed, e.g. cancelled in
    the countdown), frames, tags."""

    index: int | None
    frames: int
    duration_s: float
    tags: tuple[str, ...]
    reason: str
    uuid: str | None = None


FrameListener = Callable[[LiveFrame], None]


class _Listener:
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
        with self._cond:
            if len(self._box) >= self.MAILBOX:
                self._box.popleft()
                self.missed += 1
            self._box.append(frame)
            self._cond.notify()

    def close(self) -> None:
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


@dataclass
class _Pending:
    frame: TactileFrame
    recording: bool


class _DiskWriter:
    """Feeds the store's episode writer from a queue on its own thread, so a slow disk (a flush, a
    compression burst) never delays a tick. Only this thread touches the writer until :meth:`finish`."""

    def __init__(self, writer: EpisodeWriter) -> None:
        self.writer = writer
        self.error: BaseException | None = None
        self.rejected = 0
        self._queue: queue.SimpleQueue[tuple[str, Any] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    def append(self, row: dict[str, Any]) -> None:
        self._queue.put(("", row))

    def append_raw(self, stream: str, sample: dict[str, Any]) -> None:
        self._queue.put((stream, sample))

    def finish(self) -> None:
        """Wait until everything queued is handed to the writer."""
        self._queue.put(None)
        self._thread.join()

    def _run(self) -> None:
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
                self.rejected += 1
                log.warning("not written: %s", e)
            except Exception as e:  # disk full, I/O error: the store has rolled the episode back
                self.error = e
                log.error("writing the episode failed: %s", e)


class _Episode:
    """The live episode: the store's writer plus what the health line and the final metadata need."""

    def __init__(
        self, writer: EpisodeWriter, duration_s: float | None, t_mono: float, *, mocap_restarts0: int = 0
    ) -> None:
        self.writer = writer
        self.mocap_restarts0 = mocap_restarts0  # the recorder's restart count when the episode began
        self.mocap_restarts = 0
        self.disk = _DiskWriter(writer)
        self.duration_s = duration_s
        self.t_start = t_mono
        self.ticks = 0
        self.frames = 0
        self.valid = 0
        self.dropped = 0
        self.late = 0
        self.tags: list[str] = []
        self.notes: list[str] = []
        self.keys: frozenset[str] | None = None
        self.first_t: float | None = None
        self.last_t: float | None = None

    def mark(self, tag: str, note: str) -> None:
        if tag not in self.tags:
            self.tags.append(tag)
        self.notes.append(note)


class Recorder:
    """Records episodes from one tactile sensor and an optional mocap source into an episode store.

    Use as a context manager (or :meth:`connect` / :meth:`close`). Between episodes the tick thread keeps
    running, so listeners see live frames; :meth:`start_episode` begins recording (after the optional
    countdown), :meth:`stop` ends and commits it. All public methods are thread-safe.
    """

    def __init__(
        self,
        store: EpisodeStore,
        sensor: TactileSensor,
        mocap: MocapSource | None,
        config: RecorderConfig | None = None,
        *,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.store = store
        self.sensor = sensor
        self.mocap = mocap
        self.config = config or RecorderConfig()
        self._wall = wall_clock
        cfg = self.config
        self._bodies: tuple[str, ...] = tuple(b for b in (cfg.sensor_body, cfg.object_body) if b)
        self._buffers = {b: PoseBuffer(b, horizon_s=cfg.buffer_s) for b in self._bodies}
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._closing = False
        self._thread: threading.Thread | None = None
        self._listeners: list[_Listener] = []
        self._owned: list[Any] = []  # devices that connect() connected (and close() disconnects)
        # Commands from other threads, carried out by the tick thread.
        self._start_req: tuple[EpisodeMeta, float | None, float] | None = None  # (meta, duration_s, due_mono)
        self._stop_req: str | None = None
        self._ended = threading.Condition(self._lock)
        self._episode: _Episode | None = None
        self._results: list[EpisodeResult] = []
        self._object_name: str | None = None
        self._committed_minutes = 0.0
        self._pending: collections.deque[_Pending] = collections.deque()
        self._raw: collections.deque[MocapFrame] = collections.deque(maxlen=int(cfg.buffer_s * 400))
        self._last_index: int | None = None
        self._frame_times: collections.deque[float] = collections.deque(maxlen=int(2 * cfg.rate_hz) + 1)
        self._sensor_error: str | None = None
        self._clock_jumps = 0
        self._tick_lateness: list[float] = []
        # Mocap side, updated from the receive thread under its own lock (never held while calling out).
        self._mocap_lock = threading.Lock()
        self._mocap_latency: collections.deque[float] = collections.deque(maxlen=400)
        self._mocap_last_mono: float | None = None
        self._mocap_last_frame: int | None = None
        self._mocap_restarts = 0
        self._tracked: dict[str, bool] = dict.fromkeys(self._bodies, False)
        check_rate(self.config, self.sensor.info)

    # ------------------------------------------------------------------ lifecycle

    def connect(self) -> Recorder:
        """Connect the devices (if needed), check the rigid body names and start the tick thread."""
        with self._lock:
            if self._thread is not None:
                return self
            try:
                # The mocap first: it is quick to connect and to fail (wrong address, unknown body).
                if self.mocap is not None:
                    if not self.mocap.is_connected:
                        self.mocap.connect()
                        self._owned.append(self.mocap)
                    self._check_bodies()
                if not self.sensor.is_connected:
                    self.sensor.connect()
                    self._owned.append(self.sensor)
            except BaseException:
                self._disconnect_owned()
                raise
            if self.mocap is not None:
                self.mocap.add_listener(self._on_mocap)
            self._closing = False
            self._thread = threading.Thread(target=self._run, name="recorder-ticks", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """End any episode (committing it), stop the tick thread and the listeners, and disconnect the
        devices that :meth:`connect` connected. Safe to call twice."""
        with self._lock:
            thread = self._thread
            if thread is None:
                return
        if self.state != "idle":
            self.stop(reason="recorder closed")
        with self._lock:
            self._closing = True
            self._wake.set()
        thread.join(timeout=10)
        with self._lock:
            self._thread = None
            self._wake.clear()
            for listener in self._listeners:
                listener.close()
            self._listeners.clear()
        if self.mocap is not None:
            self.mocap.remove_listener(self._on_mocap)
        self._disconnect_owned()

    def _disconnect_owned(self) -> None:
        while self._owned:  # what connect() connected, newest first
            self._owned.pop().disconnect()

    def __enter__(self) -> Recorder:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ episodes

    def start_episode(self, meta: EpisodeMeta, *, duration_s: float | None = None) -> None:
        """Start recording an episode described by ``meta`` (an ``EpisodeMeta``).

        Recording begins on the first tick after ``config.countdown_s`` and, with ``duration_s``, stops
        by itself after ``round(duration_s * rate_hz)`` ticks. Raises ``RuntimeError`` when an episode
        is already running.
        """
        if duration_s is not None:
            check_duration(duration_s, self.config.rate_hz)
        check_store_layout(self.store, self.layout())
        self.connect()
        with self._lock:
            if self._start_req is not None or self._episode is not None:
                raise RuntimeError("an episode is already being recorded: call stop() first")
            self._stop_req = None
            self._object_name = meta.object
            self._committed_minutes = self._minutes_for(self._object_name)
            self._start_req = (meta, duration_s, time.monotonic() + self.config.countdown_s)
        log.info("episode requested for %r (countdown %.1f s)", self._object_name, self.config.countdown_s)

    def stop(self, *, reason: str = "stopped", timeout_s: float = 30.0) -> EpisodeResult | None:
        """End the current episode (or cancel its countdown) and wait until it is committed.

        Returns how it ended, or ``None`` when nothing was running.
        """
        with self._lock:
            if self._start_req is None and self._episode is None:
                return None
            self._stop_req = reason
            self._wake.set()
            n = len(self._results)
            if not self._ended.wait_for(lambda: len(self._results) > n, timeout=timeout_s):
                raise TimeoutError(f"the recorder did not end the episode within {timeout_s} s")
            return self._results[-1]

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until no episode is running or counting down (``True``), or ``timeout_s`` passed."""
        with self._lock:
            return self._ended.wait_for(lambda: self._start_req is None and self._episode is None, timeout_s)

    @property
    def last_result(self) -> EpisodeResult | None:
        """How the last episode ended (``None`` before the first one)."""
        with self._lock:
            return self._results[-1] if self._results else None

    @property
    def last_committed(self) -> EpisodeResult | None:
        """The last episode this recorder committed (``None`` before the first one)."""
        with self._lock:
            return next((r for r in reversed(self._results) if r.index is not None), None)

    def discard_last(self) -> EpisodeMeta:
        """Remove, for good, the episode this recorder committed last (to record it again at once);
        returns its metadata.

        Raises ``RuntimeError`` while an episode is being recorded, when this recorder has committed no
        episode, and when the store's last episode is no longer that one (it was discarded already):
        it never removes an episode it did not record. The dashboard's Discard last does not use this:
        it soft-deletes that episode instead, so it can be undone (see docs/dashboard.md).
        """
        with self._lock:
            if self._start_req is not None or self._episode is not None:
                raise RuntimeError("cannot discard while an episode is being recorded: stop() first")
            last = self.last_committed
            if last is None:
                raise RuntimeError("this recorder has committed no episode to discard")
            n = self.store.n_episodes
            if n == 0 or self.store.episode_meta(n - 1).uuid != last.uuid:
                raise RuntimeError(
                    f"the store's last episode is not episode {last.index} ({last.uuid}) that this "
                    "recorder committed last (discarded already?): nothing discarded"
                )
            meta = self.store.discard_last()
            self._committed_minutes = self._minutes_for(self._object_name)
            return meta

    def refresh_minutes(self) -> None:
        """Re-read the minutes recorded toward the target after the store's episodes were edited
        elsewhere (deleted, undeleted, rejected, relabelled): only active episodes count."""
        with self._lock:
            self._committed_minutes = self._minutes_for(self._object_name)

    @property
    def state(self) -> RecorderState:
        """``idle``, ``countdown`` or ``recording``."""
        with self._lock:
            if self._episode is not None:
                return "recording"
            return "countdown" if self._start_req is not None else "idle"

    @property
    def tick_lateness_s(self) -> list[float]:
        """Lateness of every tick of the current (or last) episode against its schedule (s)."""
        with self._lock:
            return list(self._tick_lateness)

    # ------------------------------------------------------------------ listeners and health

    def add_frame_listener(self, fn: FrameListener) -> Callable[[], None]:
        """Call ``fn(LiveFrame)`` for every aligned frame, on a thread of its own; returns a remover."""
        listener = _Listener(fn)
        with self._lock:
            self._listeners.append(listener)

        def remove() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)
            listener.close()

        return remove

    def status(self) -> RecorderStatus:
        """The health line now (cheap; safe to poll from any thread)."""
        cfg = self.config
        now = time.monotonic()
        # Calls into other objects first, holding none of our locks (they may call us back).
        mocap_rate = self.mocap.stats().rate_hz if self.mocap is not None else 0.0
        disk_free = self._disk_free_gb()
        with self._mocap_lock:
            mocap = self._mocap_state(now)
            latency = 1e3 * float(np.median(self._mocap_latency)) if self._mocap_latency else None
            restarts = self._mocap_restarts
            tracking = dict(self._tracked) if self.mocap is not None else {}
        with self._lock:
            ep = self._episode
            countdown = max(0.0, self._start_req[2] - now) if self._start_req and ep is None else 0.0
            times = list(self._frame_times)
            rate = 0.0
            if len(times) > 2 and times[-1] > times[0] and now - times[-1] < 2.0 / cfg.rate_hz + 0.5:
                rate = (len(times) - 1) / (times[-1] - times[0])
            episode_s = (now - ep.t_start) if ep else 0.0
            return RecorderStatus(
                state=self.state,
                object_name=self._object_name,
                countdown_left_s=countdown,
                episode_frames=ep.frames if ep else 0,
                episode_s=episode_s,
                measured_rate_hz=rate,
                rate_hz=cfg.rate_hz,
                dropped_frames=ep.dropped if ep else 0,
                late_ticks=ep.late if ep else 0,
                pose_valid_fraction=(ep.valid / ep.frames) if ep and ep.frames and self.mocap else None,
                mocap=mocap,
                mocap_rate_hz=mocap_rate,
                mocap_latency_ms=latency,
                mocap_restarts=restarts,
                tracking=tracking,
                disk_free_gb=disk_free,
                minutes_recorded=self._committed_minutes + episode_s / 60.0,
                target_minutes=cfg.target_minutes,
                clock_jumps=self._clock_jumps,
                sensor_error=self._sensor_error,
                last_episode=next((r.index for r in reversed(self._results) if r.index is not None), None),
            )

    # ------------------------------------------------------------------ mocap side (receive thread)

    def _on_mocap(self, frame: MocapFrame) -> None:
        """Mocap listener: fill the pose buffers and the raw queue. Never raises, never blocks long."""
        try:
            now = time.monotonic()
            number = int(frame.frame_number)
            with self._mocap_lock:
                if self._mocap_last_frame is not None and number < self._mocap_last_frame:
                    self._mocap_restarts += 1
                    log.warning(
                        "mocap frame numbers restarted (%d after %d): server restarted?",
                        number,
                        self._mocap_last_frame,
                    )
                self._mocap_last_frame = number
                self._mocap_last_mono = now
                self._mocap_latency.append(float(frame.t_received) - float(frame.t_exposure))
                for body in self._bodies:
                    sample = frame.bodies.get(body)
                    self._tracked[body] = bool(sample is not None and sample.valid)
            for body in self._bodies:
                sample = frame.bodies.get(body)
                if sample is not None:
                    self._buffers[body].add(float(frame.t_exposure), sample.pose, bool(sample.valid))
            self._raw.append(frame)
        except Exception:
            log.exception("bad mocap frame ignored")

    def _mocap_state(self, now: float) -> MocapState:
        if self.mocap is None:
            return "none"
        if self._mocap_last_mono is None:
            return "waiting"
        return "silent" if now - self._mocap_last_mono > self.config.mocap_silent_s else "ok"

    # ------------------------------------------------------------------ tick thread

    def _first_tick(self) -> float:
        """Monotonic time of tick 0. When the sensor's nominal rate is a multiple of ours (the simulator,
        a replayed video), ticks fall half a sensor period after its frames: jitter on either side then
        never makes a tick take the same frame twice or skip one. Otherwise any phase is as good."""
        now = time.monotonic()
        fps = self.sensor.info.rate_hz
        ratio = fps / self.config.rate_hz if fps else 0.0
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-3:
            return now
        deadline = now + 2.0
        while time.monotonic() < deadline and not self._closing:
            try:
                frame = self.sensor.read_latest(self.config.max_frame_age_ms)
            except HardwareError:
                time.sleep(0.02)
                continue
            mid = frame.timestamp + 0.5 / fps - self._wall() + time.monotonic()  # wall -> monotonic
            return mid - math.ceil((mid - time.monotonic()) * self.config.rate_hz) / self.config.rate_hz
        return time.monotonic()

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        t0 = self._first_tick()
        clock_base = self._wall() - time.monotonic()
        k = 0
        while True:
            k += 1
            due = t0 + k * period
            delay = due - time.monotonic()
            if delay > 0:
                self._wake.wait(delay)
            with self._lock:
                self._wake.clear()
                if self._closing:
                    return
            now = time.monotonic()
            if now < due:  # woken early by stop(): handle it, keep the schedule
                k -= 1
                self._commands(now, on_tick=False)
                continue
            lateness = now - due
            missed = int(lateness // period)
            k += missed  # skip ticks that are already past rather than bursting to catch up
            clock_base = self._check_clock(now, clock_base)
            try:
                self._tick(now, lateness, missed)
            except Exception:
                log.exception("recorder tick failed")
                self._end_episode("recorder error (see the log)", tag="recorder_error")

    def _tick(self, now: float, lateness: float, missed: int) -> None:
        self._commands(now)
        ep = self._episode
        if ep is not None and ep.disk.error is not None:
            self._end_episode("store write failed")
            ep = None
        if ep is not None and self.mocap is not None:
            self._mark_mocap_faults(ep, now)
        if ep is not None:
            ep.ticks += 1 + missed
            self._tick_lateness.append(lateness)
            ep.dropped += missed
            if missed or lateness > 0.5 / self.config.rate_hz:
                ep.late += 1
        frame = self._read_frame()
        if frame is not None:
            self._frame_times.append(now)
            self._pending.append(_Pending(frame, recording=ep is not None))
        elif ep is not None:
            ep.dropped += 1
        self._flush_pending(force=False)
        self._drain_raw()

    def _mark_mocap_faults(self, ep: _Episode, now: float) -> None:
        """Tag the episode when the mocap fell silent or restarted during it (poses invalid meanwhile)."""
        with self._mocap_lock:
            state = self._mocap_state(now)
            restarts = self._mocap_restarts - ep.mocap_restarts0
        # "waiting": not one frame since the source connected (a server that answers but does not
        # stream, multicast that does not reach us): as silent as a stream that stopped.
        never = state == "waiting" and now - ep.t_start > self.config.mocap_silent_s
        if (state == "silent" or never) and TAG_MOCAP_SILENT not in ep.tags:
            if never:
                ep.mark(TAG_MOCAP_SILENT, "no mocap frame at all since the mocap source connected")
                log.warning(
                    "no mocap frame has arrived since connecting: the poses of this episode are not valid"
                )
            else:
                ep.mark(TAG_MOCAP_SILENT, f"no mocap frame for over {self.config.mocap_silent_s} s")
                log.warning("mocap is silent: the poses of the coming frames are not valid")
        if restarts > ep.mocap_restarts:
            ep.mocap_restarts = restarts
            ep.mark(TAG_MOCAP_RESTARTED, "mocap server restarted (frame numbers went back)")

    def _commands(self, now: float, *, on_tick: bool = True) -> None:
        """Carry out stop requests (at once) and starts and duration ends (on a tick, so an episode
        of ``duration_s`` has exactly ``round(duration_s * rate_hz)`` ticks)."""
        with self._lock:
            reason, self._stop_req = self._stop_req, None
            ep = self._episode
            if reason is not None and ep is None and self._start_req is not None:
                self._start_req = None
                self._results.append(EpisodeResult(None, 0, 0.0, (), f"cancelled: {reason}"))
                self._ended.notify_all()
                return
        if reason is not None and ep is not None:
            self._end_episode(reason)
            return
        if not on_tick:
            return
        if (
            ep is not None
            and ep.duration_s is not None
            and ep.ticks >= round(ep.duration_s * self.config.rate_hz)
        ):
            self._end_episode("duration reached")
            return
        start = self._start_req
        if start is not None and now >= start[2]:
            if self._mocap_warming(now - start[2]):
                return  # still "countdown": the first frames would have no pose yet
            self._begin(start[0], start[1], now)

    def _mocap_warming(self, waited_s: float) -> bool:
        """True while the mocap stream does not yet cover the last 0.2 s (just connected), for at most
        ``_MOCAP_START_WAIT_S``; then recording starts anyway and the health line says why poses fail."""
        if self.mocap is None:
            return False
        since = self._wall() - 0.2
        covered = all((span := b.span()) is not None and span[0] <= since for b in self._buffers.values())
        if covered:
            return False
        if waited_s < _MOCAP_START_WAIT_S:
            return True
        log.warning("starting without mocap coverage: no mocap frames for %s yet", ", ".join(self._bodies))
        return False

    def _begin(self, meta: EpisodeMeta, duration_s: float | None, now: float) -> None:
        writer = self.store.begin_episode(meta)
        with self._mocap_lock:
            restarts = self._mocap_restarts
        with self._lock:
            self._episode = _Episode(writer, duration_s, now, mocap_restarts0=restarts)
            self._start_req = None
            self._tick_lateness = []
            self._pending.clear()  # frames read before the start belong to no episode
            # Keep a little raw history before the first frame: its pose is interpolated from it.
            horizon = self._wall() - 0.5
            while self._raw and float(self._raw[0].t_exposure) < horizon:
                self._raw.popleft()
        log.info("recording %r", meta.object)

    def _end_episode(self, reason: str, *, tag: str | None = None, note: str | None = None) -> None:
        ep = self._episode
        if ep is None:
            return
        if tag:
            ep.mark(tag, note or reason)
        self._flush_pending(force=True, wait_s=self.config.align_wait_s)
        self._drain_raw()
        duration = (ep.last_t - ep.first_t) if ep.first_t is not None and ep.last_t is not None else 0.0
        ep.disk.finish()
        index: int | None = None
        try:
            if ep.disk.error is not None:
                raise ep.disk.error
            self._finalize_meta(ep)
            index = ep.writer.commit()
        except Exception as e:
            log.error("episode not committed: %s", e)
            ep.writer.abort()
            reason = f"{reason}; not committed: {e}"
        result = EpisodeResult(
            index,
            ep.writer.n_frames if index is not None else 0,
            duration,
            tuple(ep.tags),
            reason,
            uuid=ep.writer.meta.uuid if index is not None else None,
        )
        with self._lock:
            self._episode = None
            self._committed_minutes = self._minutes_for(self._object_name)
            self._results.append(result)
            self._ended.notify_all()
        log.info(
            "episode %s ended (%s): %d frames, %.1f s, tags %s", index, reason, ep.frames, duration, ep.tags
        )

    def _read_frame(self) -> TactileFrame | None:
        """The sensor's newest frame if it is new since the last tick, else ``None``."""
        try:
            frame = self.sensor.read_latest(self.config.max_frame_age_ms)
        except ReadTimeout as e:
            log.debug("no fresh frame: %s", e)
            return None
        except DeviceDisconnected as e:
            if self._sensor_error is None:
                log.error("sensor disconnected: %s", e)
            self._sensor_error = str(e)
            if self._episode is not None:
                self._end_episode("sensor disconnected", tag=TAG_SENSOR_DISCONNECTED, note=str(e))
            return None
        except HardwareError as e:
            log.warning("sensor read failed: %s", e)
            return None
        if self._sensor_error is not None:
            log.info("sensor delivers frames again")
            self._sensor_error = None
        if frame is None or frame.index == self._last_index:
            return None
        self._last_index = frame.index
        return frame

    def _ready(self, t: float) -> bool:
        """Whether every body has a mocap sample past ``t``, so that ``t`` is bracketed."""
        tq = t + self.config.latency_offset_s
        for buf in self._buffers.values():
            latest = buf.latest()
            if latest is None or latest.t < tq:
                return False
        return True

    def _flush_pending(self, *, force: bool, wait_s: float = 0.0) -> None:
        """Align and emit the pending frames, oldest first, that can be aligned (or waited long enough)."""
        deadline = time.monotonic() + wait_s
        while self._pending:
            head = self._pending[0]
            t = float(head.frame.timestamp)
            if self.mocap is not None and not self._ready(t):
                waited_out = self._wall() - t > self.config.align_wait_s
                if not (waited_out or (force and time.monotonic() >= deadline)):
                    if force:
                        time.sleep(0.005)
                        continue
                    return
            self._pending.popleft()
            self._emit(head)

    def _emit(self, item: _Pending) -> None:
        cfg = self.config
        frame = item.frame
        pose: np.ndarray | None = None
        valid = False
        if self.mocap is not None:
            sensor_buf = self._buffers[cfg.sensor_body] if cfg.sensor_body else None
            pose, valid = align_pose(
                float(frame.timestamp),
                sensor_buf,
                self._buffers[cfg.object_body],
                max_gap_s=cfg.max_gap_s,
                latency_offset_s=cfg.latency_offset_s,
            )
        ep = self._episode if item.recording else None
        episode_frame = None
        if ep is not None:
            self._write(ep, frame, pose, valid)
            episode_frame = ep.frames - 1
        live = LiveFrame(
            image=frame.image,
            timestamp=float(frame.timestamp),
            index=int(frame.index),
            pose=pose,
            pose_valid=valid,
            true_pose=frame.true_pose,
            shear=frame.shear,
            recording=ep is not None,
            episode_frame=episode_frame,
        )
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            listener.offer(live)

    def _write(self, ep: _Episode, frame: TactileFrame, pose: np.ndarray | None, valid: bool) -> None:
        row: dict[str, Any] = {
            TACTILE_KEY: frame.image,
            TIMESTAMP_KEY: np.float64(frame.timestamp),
        }
        if pose is not None:
            row[POSE6D_KEY] = pose.astype(np.float32)
            row[POSE3D_KEY] = pose[3:].astype(np.float32)
            row[POSE_VALID_KEY] = np.bool_(valid)
        if frame.shear is not None:
            row[SHEAR_KEY] = np.asarray(frame.shear, dtype=np.float32)
        if frame.true_pose is not None:
            row[TRUE_POSE6D_KEY] = np.asarray(frame.true_pose, dtype=np.float32)
        if ep.keys is None:
            ep.keys = frozenset(row)
        elif SHEAR_KEY in ep.keys and SHEAR_KEY not in row:
            # Marker tracking lost for a frame: keep the episode's columns (the store needs one key set).
            row[SHEAR_KEY] = np.full((*MARKER_GRID, 2), np.nan, np.float32)
        ep.disk.append(row)
        ep.frames += 1
        ep.valid += int(valid)
        t = float(frame.timestamp)
        ep.first_t = t if ep.first_t is None else ep.first_t
        ep.last_t = t

    def _drain_raw(self) -> None:
        """Write the queued mocap frames to the raw stream (only during an episode)."""
        ep = self._episode
        if ep is None:
            return
        stream = self.config.raw_stream
        while self._raw:
            frame = self._raw.popleft()
            sample: dict[str, Any] = {
                TIMESTAMP_KEY: np.float64(frame.t_exposure),
                "t_received": np.float64(frame.t_received),
                "frame_number": np.int64(frame.frame_number),
            }
            for body in self._bodies:
                s = frame.bodies.get(body)
                sample[f"{body}_pose"] = np.asarray(
                    s.pose if s is not None else np.full(7, np.nan), np.float32
                )
                sample[f"{body}_valid"] = np.bool_(s is not None and s.valid)
            ep.disk.append_raw(stream, sample)

    def _check_clock(self, now: float, base: float) -> float:
        """Detect a wall-clock step (wall minus monotonic changed); returns the new base."""
        new_base = self._wall() - now
        step = new_base - base
        if abs(step) > self.config.clock_jump_s:
            self._clock_jumps += 1
            note = f"wall clock stepped by {step:+.3f} s"
            log.warning(
                "%s (ticks keep their monotonic schedule; frame timestamps follow the wall clock)", note
            )
            if self._episode is not None:
                self._episode.mark(TAG_CLOCK_JUMP, note)
        return new_base

    def frame_keys(self) -> frozenset[str]:
        """The per-frame keys this recorder writes (see :func:`frame_keys`)."""
        return frame_keys(self.sensor.info, with_mocap=self.mocap is not None)

    def layout(self) -> RigLayout:
        """What this recorder writes into its store (see :func:`rig_layout`)."""
        return rig_layout(self.sensor.info, self.config, with_mocap=self.mocap is not None)

    def _check_bodies(self) -> None:
        names = list(self.mocap.rigid_bodies)
        missing = [b for b in self._bodies if b not in names]
        if names and missing:
            raise UnknownRigidBody(
                f"rigid bodies {missing} are not streamed by the mocap server (it has {names}); "
                "check the names in Motive or pass --sensor-body / --object-body"
            )

    # ------------------------------------------------------------------ store side

    def _finalize_meta(self, ep: _Episode) -> None:
        """Put the recorder's marks (tags, notes) and counters in the episode's metadata."""
        meta = ep.writer.meta
        tags = [*meta.tags, *(t for t in ep.tags if t not in meta.tags)]
        notes = "\n".join(n for n in (meta.notes, *ep.notes) if n)
        stats = {
            "frames": ep.writer.n_frames,
            "dropped_frames": ep.dropped + ep.disk.rejected,
            "late_ticks": ep.late,
            "pose_valid_fraction": (ep.valid / ep.frames) if ep.frames and self.mocap is not None else None,
            "clock_jumps": self._clock_jumps,
            "mocap_restarts": ep.mocap_restarts,
        }
        extra = {**meta.extra, "recording": stats}
        if self.mocap is not None:
            extra[POSE_FRAME_EXTRA] = self.layout().pose_frame
        ep.writer.meta = meta.model_copy(update={"tags": tags, "notes": notes, "extra": extra})

    def _minutes_for(self, object_name: str | None) -> float:
        """Minutes of active committed episodes of ``object_name`` in the store."""
        if object_name is None:
            return 0.0
        metas = self.store.episode_metas()
        return sum((m.duration_s or 0.0) for m in metas if m.object == object_name and m.is_active) / 60.0

    def _disk_free_gb(self) -> float | None:
        try:
            return shutil.disk_usage(self.store.path).free / 1e9
        except OSError:
            return None


_POSE_KEYS = frozenset({POSE6D_KEY, POSE3D_KEY, POSE_VALID_KEY})


def frame_keys(info: SensorInfo, *, with_mocap: bool) -> frozenset[str]:
    """The per-frame keys a rig writes: the image and its time, the poses with a mocap source,
    ``shear`` from a sensor with markers, ``true_6Dpose`` from the simulator."""
    keys = {TACTILE_KEY, TIMESTAMP_KEY}
    if with_mocap:
        keys |= _POSE_KEYS
    if info.markers:
        keys.add(SHEAR_KEY)
    if info.kind == "sim":
        keys.add(TRUE_POSE6D_KEY)
    return frozenset(keys)


def check_store_keys(store: EpisodeStore, keys: frozenset[str]) -> None:
    """Raise ``FrameError`` when ``store`` already holds frames with other keys than ``keys``.

    A store takes one key set, so such an episode could never be committed: saying so before the
    countdown beats recording for minutes and failing on every frame.
    """
    required = store.required_keys  # None while any key set is accepted (a store of ours, no frames)
    if required is None:
        return
    have = set(required)
    missing, extra = sorted(have - keys), sorted(keys - have)
    if not (missing or extra):
        return
    parts = [f"this rig would not write {missing}"] if missing else []
    parts += [f"it would write {extra}, which the dataset does not have"] if extra else []
    if _POSE_KEYS & set(missing):
        hint = "record with mocap (--mocap sim or --mocap natnet://HOST[:PORT]) or into another dataset"
    elif _POSE_KEYS & set(extra):
        hint = "record with --mocap none or into another dataset"
    else:
        hint = "record with the sensor set-up this dataset was made with, or into another dataset"
    raise FrameError(f"{store.path} was recorded with other keys: {'; '.join(parts)}; {hint}")


#: Longest episode ``duration_s`` accepted (a day): a typo such as ``inf`` or ``1e308`` is refused.
MAX_EPISODE_S = 24 * 3600.0

PoseFrame = Literal["sensor", "world"]
#: Where an episode's ``extra`` says which frame its ``6Dpose`` is in (see :func:`pose_frame_of`).
POSE_FRAME_EXTRA = "pose_frame"

#: Raw mocap fields written per sample, besides ``<body>_pose`` and ``<body>_valid`` per rigid body.
_RAW_BASE_FIELDS = (TIMESTAMP_KEY, "t_received", "frame_number")


def check_duration(duration_s: float, rate_hz: float, *, name: str = "duration_s") -> None:
    """Raise ``ValueError`` (starting with ``name``) unless ``duration_s`` is finite, at most
    ``MAX_EPISODE_S`` and lasts at least one tick at ``rate_hz``."""
    if not math.isfinite(duration_s) or not 0 < duration_s <= MAX_EPISODE_S:
        raise ValueError(
            f"{name}: {duration_s!r} is out of range (allowed: > 0 and <= {MAX_EPISODE_S:g} s, a day)"
        )
    if round(duration_s * rate_hz) < 1:
        raise ValueError(f"{name}: {duration_s:g} s is shorter than one tick (1/{rate_hz:g} s)")


def raw_fields(bodies: tuple[str, ...]) -> frozenset[str]:
    """The fields of a raw mocap sample recorded for rigid ``bodies``."""
    return frozenset((*_RAW_BASE_FIELDS, *(f"{b}_{part}" for b in bodies for part in ("pose", "valid"))))


@dataclass(frozen=True)
class RigLayout:
    """What a rig writes into a store, all of which must match the store's earlier episodes: the
    per-frame ``keys``, the raw mocap stream and its fields (``None``/empty without mocap) and the frame
    of reference of ``6Dpose``: ``"sensor"`` (``T_sensor_object``) or ``"world"`` (single-body mode)."""

    keys: frozenset[str]
    raw_stream: str | None = None
    raw_fields: frozenset[str] = frozenset()
    pose_frame: PoseFrame | None = None


def rig_layout(info: SensorInfo, config: RecorderConfig, *, with_mocap: bool) -> RigLayout:
    """The :class:`RigLayout` of a sensor described by ``info`` recording with ``config``."""
    keys = frame_keys(info, with_mocap=with_mocap)
    if not with_mocap:
        return RigLayout(keys)
    bodies = tuple(b for b in (config.sensor_body, config.object_body) if b)
    frame: PoseFrame = "sensor" if config.sensor_body else "world"
    return RigLayout(keys, config.raw_stream, raw_fields(bodies), frame)


def pose_frame_of(meta: EpisodeMeta) -> PoseFrame | None:
    """The frame of an episode's ``6Dpose``: recorded in ``extra["pose_frame"]``; for episodes recorded
    before that, read from the recorder settings the CLI kept (``extra["recorder"]["sensor_body"]``);
    ``None`` when the metadata does not say."""
    frame = meta.extra.get(POSE_FRAME_EXTRA)
    if frame in ("sensor", "world"):
        return frame
    recorder = meta.extra.get("recorder")
    if isinstance(recorder, dict) and "sensor_body" in recorder:
        return "sensor" if recorder["sensor_body"] else "world"
    return None


def check_store_layout(store: EpisodeStore, layout: RigLayout) -> None:
    """Raise ``FrameError`` when ``store`` holds episodes that ``layout`` does not match: other frame
    keys (:func:`check_store_keys`), another pose frame of reference (world poses beside sensor-frame
    ones in one ``6Dpose`` array), or other raw mocap fields (other rigid bodies: the raw stream would
    be lost). Said before the countdown, not after minutes of recording."""
    check_store_keys(store, layout.keys)
    if store.n_frames == 0 or layout.pose_frame is None:
        return
    frames = {f for f in map(pose_frame_of, store.episode_metas()) if f is not None}
    if not frames and isinstance(store.conventions, dict) and POSE6D_KEY in store.keys:
        frames = {store.conventions.get("pose_frame")} & {"sensor", "world"}
    if frames and frames != {layout.pose_frame}:
        have = " and ".join(sorted(frames))
        how = "--sensor-body none (single-body mode)" if "world" in frames else "a --sensor-body"
        raise FrameError(
            f"{store.path} holds {have}-frame poses (6Dpose) but this rig would record "
            f"{layout.pose_frame}-frame poses; record with {how} like its other episodes, or into another "
            "dataset"
        )
    have_fields = _raw_stream_fields(store, layout.raw_stream) if layout.raw_stream else None
    if have_fields is not None and have_fields != layout.raw_fields:
        raise FrameError(
            f"{store.path} keeps raw mocap stream {layout.raw_stream!r} with fields {sorted(have_fields)}, "
            f"but this rig would record {sorted(layout.raw_fields)} (other rigid bodies); record with the "
            "--sensor-body / --object-body names of its other episodes, or into another dataset"
        )


def _raw_stream_fields(store: EpisodeStore, stream: str) -> frozenset[str] | None:
    """The fields of raw ``stream`` in ``store`` (``raw/<stream>/data/<field>``), ``None`` if absent."""
    if stream not in store.raw_streams:
        return None
    group = zarr.open_group(str(store.zarr_path), path=f"raw/{stream}/data", mode="r", zarr_format=2)
    return frozenset(group.array_keys())


def check_rate(config: RecorderConfig, info: SensorInfo) -> None:
    """Raise ``ValueError`` when ``config.rate_hz`` exceeds the sensor's frame rate."""
    fps = info.rate_hz
    if fps and config.rate_hz > float(fps) + 1e-6:
        raise ValueError(f"rate_hz {config.rate_hz} exceeds the frame rate of {info.spec} ({fps} Hz)")


@dataclass
class Rig:
    """The devices of one recording: a sensor, a mocap source (or ``None``) and, in simulation, the
    scenario both follow (``None`` with real hardware)."""

    sensor: TactileSensor
    mocap: MocapSource | None
    scenario: Scenario | None


def open_rig(
    sensor_spec: str,
    mocap_spec: str,
    *,
    object_name: str,
    sensor_body: str | None = "sensor",
    object_body: str = "usb_plug",
    seed: int = 0,
    motion: str = "pose",
    mocap_rate_hz: float = 120.0,
    start_time: float | None = None,
    sensor_options: dict[str, Any] | None = None,
) -> Rig:
    """Open (not connect) the sensor and mocap source named on the command line.

    ``sensor_spec``: ``sim``, ``sim:OBJECT``, ``gelsight[:SERIAL]``, ``video:PATH``; ``mocap_spec``:
    ``none``, ``sim``, ``natnet://HOST[:PORT]``. In simulation one :class:`hardware.sim.Scenario`
    (object, ``seed``, ``motion``, ``start_time``, default now) drives both the simulated Mini and the
    simulated Motive, which runs in this process and is reached over real UDP on loopback. The sim
    object is the one in ``sim:OBJECT``, else ``object_name`` (which must then be a library object).
    ``sensor_options`` go to the sensor's constructor (e.g. ``render_size=(120, 160)`` for the sim).
    """
    from hardware.mocap import open_mocap
    from hardware.sensor import open_sensor

    kind, _, arg = sensor_spec.partition(":")
    sim_sensor = kind.strip().lower() == "sim"
    sim_mocap = mocap_spec.strip().lower() == "sim"
    scenario = None
    if sim_sensor or sim_mocap:
        from hardware.sim import OBJECT_NAMES, Scenario, UnknownObject

        sim_object = (arg if sim_sensor else "") or object_name
        if sim_object not in OBJECT_NAMES:
            raise UnknownObject(
                f"the simulator has no object {sim_object!r} (known: {', '.join(OBJECT_NAMES)}); "
                "pass --object with one of them or --sensor sim:OBJECT"
            )
        scenario = Scenario(sim_object, seed, motion, time.time() if start_time is None else start_time)  # type: ignore[arg-type]
    options = dict(sensor_options or {})
    if sim_sensor:
        options["scenario"] = scenario
    sensor = open_sensor(sensor_spec, **options)
    bodies = [b for b in (sensor_body, object_body) if b]
    if sim_mocap:
        from hardware.natnet.sim_motive import SimMotiveConfig

        sc = scenario.config  # type: ignore[union-attr]  (set above whenever the mocap is simulated)
        sim = SimMotiveConfig(
            rate_hz=mocap_rate_hz,
            sensor_body=sensor_body or "sensor",
            object_body=object_body,
            object=sc.object_name,
            seed=sc.seed,
            motion=sc.motion,
            start_time=sc.start_time,
        )
        mocap = open_mocap("sim", bodies=bodies, sim=sim)
    else:
        mocap = open_mocap(mocap_spec, bodies=bodies)
    return Rig(sensor, mocap, scenario)
