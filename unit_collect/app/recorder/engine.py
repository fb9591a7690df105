"""The 10 Hz recorder: tactile frames + time-aligned mocap poses, written through the episode store.

One :class:`Recorder` owns one tactile sensor and (optionally) one mocap source. It runs a tick thread
on an absolute schedule (tick ``k`` is due at ``t0 + k / rate_hz`` on ``time.monotonic``, so it never
drifts, and a wall-clock step cannot disturb it). Each tick takes the newest frame captured in its
period (``(due - 1/rate_hz, due]`` on the frames' capture clock), aligns the mocap poses to that frame's
capture time (:class:`~unit_collect.app.recorder.mocap_health.MocapMonitor`) and, while an episode is
recording, hands it to the store's live episode writer; the raw mocap stream is kept beside it.

Frames come from :meth:`hardware.sensor.TactileSensor.read_since` (every frame since the last one
seen), so a tick thread that runs late still takes the frames of the ticks it missed; which frame a
tick takes, and why one got none, is :mod:`~unit_collect.app.recorder.ticks`' business. Every tick
writes a frame or counts one lost, by cause (:class:`~unit_collect.app.recorder.config.FrameLosses`).
Frames wait for the mocap sample after their capture time (at most ``align_wait_s``) before they are
written (:class:`~unit_collect.app.recorder.mocap_health.PoseAligner`).

Faults: a :class:`~hardware.errors.DeviceDisconnected` from the sensor ends the episode cleanly (every
frame so far is committed; tagged ``sensor_disconnected``); a silent or restarted mocap server makes
``pose_valid`` false, shows in :meth:`Recorder.status` and tags the episode (``mocap_silent``,
``mocap_restarted``) without ending it, since its tactile frames stay good; a wall-clock step is
detected (wall minus monotonic changes), logged and tagged ``clock_jump``.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hardware.errors import DeviceDisconnected, HardwareError, UnknownRigidBody
from hardware.mocap import MocapSource
from hardware.priority import raise_thread_priority
from hardware.sensor import TactileFrame, TactileSensor
from unit_collect.app.recorder.config import (
    TAG_CLOCK_JUMP,
    TAG_MOCAP_RESTARTED,
    TAG_MOCAP_SILENT,
    TAG_SENSOR_DISCONNECTED,
    EpisodeResult,
    FrameListener,
    FrameLosses,
    LiveFrame,
    RecorderConfig,
    RecorderState,
    RecorderStatus,
)
from unit_collect.app.recorder.episode import LiveEpisode, disk_free_gb, minutes_recorded
from unit_collect.app.recorder.layout import (
    POSE_FRAME_EXTRA,
    RigLayout,
    check_duration,
    check_rate,
    check_store_layout,
    frame_keys,
    rig_layout,
)
from unit_collect.app.recorder.mocap_health import MocapMonitor, PoseAligner
from unit_collect.app.recorder.threads import ListenerThread
from unit_collect.app.recorder.ticks import ClockWatch, FrameSampler, first_tick
from unit_collect.core.store import EpisodeMeta, EpisodeStore

log = logging.getLogger(__name__)

_MOCAP_START_WAIT_S = 3.0  # longest an episode start waits for a just-connected mocap stream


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
        self._monitor = MocapMonitor(self.config, enabled=mocap is not None)
        self._bodies = self._monitor.bodies
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._closing = False
        self._thread: threading.Thread | None = None
        self._listeners: list[ListenerThread] = []
        self._owned: list[Any] = []  # devices that connect() connected (and close() disconnects)
        # Commands from other threads, carried out by the tick thread.
        self._start_req: tuple[EpisodeMeta, float | None, float] | None = None  # (meta, duration_s, due_mono)
        self._stop_req: str | None = None
        self._ended = threading.Condition(self._lock)
        self._episode: LiveEpisode | None = None
        self._ending = False
        self._results: list[EpisodeResult] = []
        self._object_name: str | None = None
        self._committed_minutes = 0.0
        # Tick thread only: the ticks waiting for their frame, the frames waiting for their poses.
        self._sampler = FrameSampler(sensor, self.config, wall_clock)
        self._aligner = PoseAligner(self._monitor)
        self._frame_times: collections.deque[float] = collections.deque(
            maxlen=int(2 * self.config.rate_hz) + 1
        )
        self._sensor_error: str | None = None
        self._clock_jumps = 0
        self._tick_lateness: list[float] = []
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
                self.mocap.add_listener(self._monitor.on_mocap)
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
            self.mocap.remove_listener(self._monitor.on_mocap)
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
            self._committed_minutes = minutes_recorded(self.store, self._object_name)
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
            self._committed_minutes = minutes_recorded(self.store, self._object_name)
            return meta

    def refresh_minutes(self) -> None:
        """Re-read the minutes recorded toward the target after the store's episodes were edited
        elsewhere (deleted, undeleted, rejected, relabelled): only active episodes count."""
        with self._lock:
            self._committed_minutes = minutes_recorded(self.store, self._object_name)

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
        listener = ListenerThread(fn)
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
        disk_free = disk_free_gb(self.store.path)
        mocap = self._monitor.health(now)
        with self._lock:
            ep = self._episode
            countdown = max(0.0, self._start_req[2] - now) if self._start_req and ep is None else 0.0
            times = list(self._frame_times)  # capture times of the frames taken lately
            rate = 0.0
            if len(times) > 2 and times[-1] > times[0] and self._wall() - times[-1] < 2.0 / cfg.rate_hz + 0.5:
                rate = (len(times) - 1) / (times[-1] - times[0])
            episode_s = (now - ep.t_start) if ep else 0.0
            losses = ep.losses() if ep else FrameLosses()
            last = self._results[-1] if self._results else None
            return RecorderStatus(
                state=self.state,
                object_name=self._object_name,
                countdown_left_s=countdown,
                episode_frames=ep.frames if ep else 0,
                episode_s=episode_s,
                measured_rate_hz=rate,
                rate_hz=cfg.rate_hz,
                dropped_frames=losses.total,
                frames_lost=losses,
                last_episode_frames_lost=last.frames_lost if last is not None else None,
                late_ticks=ep.late if ep else 0,
                pose_valid_fraction=(ep.valid / ep.frames) if ep and ep.frames and self.mocap else None,
                mocap=mocap.state,
                mocap_rate_hz=mocap_rate,
                mocap_latency_ms=mocap.latency_ms,
                mocap_restarts=mocap.restarts,
                tracking=mocap.tracking,
                disk_free_gb=disk_free,
                minutes_recorded=self._committed_minutes + episode_s / 60.0,
                target_minutes=cfg.target_minutes,
                clock_jumps=self._clock_jumps,
                sensor_error=self._sensor_error,
                last_episode=next((r.index for r in reversed(self._results) if r.index is not None), None),
            )

    def frame_keys(self) -> frozenset[str]:
        """The per-frame keys this recorder writes (see :func:`frame_keys`)."""
        return frame_keys(self.sensor.info, with_mocap=self.mocap is not None)

    def layout(self) -> RigLayout:
        """What this recorder writes into its store (see :func:`rig_layout`)."""
        return rig_layout(self.sensor.info, self.config, with_mocap=self.mocap is not None)

    def _check_bodies(self) -> None:
        names = list(self.mocap.rigid_bodies)  # type: ignore[union-attr]  (called with a mocap source)
        missing = [b for b in self._bodies if b not in names]
        if names and missing:
            raise UnknownRigidBody(
                f"rigid bodies {missing} are not streamed by the mocap server (it has {names}); "
                "check the names in Motive or pass --sensor-body / --object-body"
            )

    # ------------------------------------------------------------------ tick thread

    def _run(self) -> None:
        raise_thread_priority()  # a tick must not wait behind the web server or a job (hardware.priority)
        period = 1.0 / self.config.rate_hz
        t0 = first_tick(self.sensor, self.config, self._wall, lambda: self._closing)
        clock = ClockWatch(self._wall, self.config.clock_jump_s)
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
                self._guarded(self._commands, now, on_tick=False)
                continue
            missed = int((now - due) // period)
            dues = [due + i * period for i in range(missed + 1)]  # this tick and those already past
            k += missed
            step = clock.check(now)
            if step is not None:
                self._clock_jumped(step)
            self._guarded(self._tick, now, [now - d for d in dues], [d + clock.base for d in dues])

    def _clock_jumped(self, step: float) -> None:
        self._clock_jumps += 1
        note = f"wall clock stepped by {step:+.3f} s"
        log.warning("%s (ticks keep their monotonic schedule; frame timestamps follow the wall clock)", note)
        if self._episode is not None:
            self._episode.mark(TAG_CLOCK_JUMP, note)

    def _guarded(self, fn: Callable[..., None], *args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except Exception:
            log.exception("recorder tick failed")
            self._end_episode("recorder error (see the log)", tag="recorder_error")

    def _tick(self, now: float, lateness: list[float], dues_wall: list[float]) -> None:
        """Run the ticks due at ``dues_wall`` (this one and any already past), ``lateness`` s late."""
        self._commands(now)
        ep = self._episode
        if ep is not None and ep.disk.error is not None:
            self._end_episode("store write failed")
            ep = None
        if ep is not None and self.mocap is not None:
            self._mark_mocap_faults(ep, now)
        recording = len(dues_wall)
        if ep is not None:
            if ep.duration_s is not None:  # the episode's last ticks; later ones are live preview again
                recording = max(0, min(recording, round(ep.duration_s * self.config.rate_hz) - ep.ticks))
            ep.ticks += recording
            self._tick_lateness.extend(lateness[:recording])
            if len(dues_wall) > 1 or lateness[0] > 0.5 / self.config.rate_hz:
                ep.late += 1
        self._sampler.add_ticks(dues_wall, recording if ep is not None else 0)
        self._collect()
        self._flush_pending(force=False)
        self._drain_raw()

    def _collect(self, *, force: bool = False) -> None:
        """Read the sensor's new frames and close every tick whose frame is known (``force``: the
        episode's ticks now); taken frames wait for their poses, lost ones are counted by cause."""
        try:
            if self._sampler.poll() and self._sensor_error is not None:
                log.info("sensor delivers frames again")
                self._sensor_error = None
        except DeviceDisconnected as e:
            if self._sensor_error is None:
                log.error("sensor disconnected: %s", e)
            self._sensor_error = str(e)
            if self._episode is not None and not self._ending:
                self._end_episode("sensor disconnected", tag=TAG_SENSOR_DISCONNECTED, note=str(e))
        except HardwareError as e:
            log.warning("sensor read failed: %s", e)
        ep = self._episode
        for tick in self._sampler.close(force=force):
            if tick.frame is not None:
                self._frame_times.append(float(tick.frame.timestamp))
                self._aligner.push(tick.frame, tick.recording)
            elif tick.recording and ep is not None:
                if tick.cause == "recorder":
                    ep.lost_recorder += 1
                else:
                    ep.lost_sensor += 1

    def _mark_mocap_faults(self, ep: LiveEpisode, now: float) -> None:
        """Tag the episode when the mocap fell silent or restarted during it (poses invalid meanwhile)."""
        note = self._monitor.episode_faults(now, now - ep.t_start)
        if note is not None and TAG_MOCAP_SILENT not in ep.tags:
            ep.mark(TAG_MOCAP_SILENT, note)
            log.warning("mocap: %s: the poses of the coming frames are not valid", note)
        restarts = self._monitor.restarts - ep.mocap_restarts0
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
        if self.mocap is None or self._monitor.covers(self._wall() - 0.2):
            return False
        if waited_s < _MOCAP_START_WAIT_S:
            return True
        log.warning("starting without mocap coverage: no mocap frames for %s yet", ", ".join(self._bodies))
        return False

    def _begin(self, meta: EpisodeMeta, duration_s: float | None, now: float) -> None:
        writer = self.store.begin_episode(meta)
        with self._lock:
            self._episode = LiveEpisode(writer, duration_s, now, mocap_restarts0=self._monitor.restarts)
            self._start_req = None
            self._tick_lateness = []
        # Keep a little raw history before the first frame: its pose is interpolated from it.
        self._monitor.trim_raw(self._wall() - 0.5)
        log.info("recording %r", meta.object)

    def _end_episode(self, reason: str, *, tag: str | None = None, note: str | None = None) -> None:
        ep = self._episode
        if ep is None or self._ending:
            return
        self._ending = True
        try:
            if tag:
                ep.mark(tag, note or reason)
            self._close_episode_ticks()
            self._flush_pending(force=True, wait_s=self.config.align_wait_s)
            self._drain_raw()
            duration = ep.duration
            ep.disk.finish()
            index: int | None = None
            try:
                if ep.disk.error is not None:
                    raise ep.disk.error
                extra = {POSE_FRAME_EXTRA: self.layout().pose_frame} if self.mocap is not None else {}
                ep.finalize_meta(
                    with_mocap=self.mocap is not None, clock_jumps=self._clock_jumps, extra=extra
                )
                index = ep.writer.commit()
            except Exception as e:
                log.error("episode not committed: %s", e)
                ep.writer.abort()
                reason = f"{reason}; not committed: {e}"
            losses = ep.losses()
            result = EpisodeResult(
                index,
                ep.writer.n_frames if index is not None else 0,
                duration,
                tuple(ep.tags),
                reason,
                uuid=ep.writer.meta.uuid if index is not None else None,
                frames_lost=losses,
            )
            with self._lock:
                self._episode = None
                self._committed_minutes = minutes_recorded(self.store, self._object_name)
                self._results.append(result)
                self._ended.notify_all()
        finally:
            self._ending = False
        log.info(
            "episode %s ended (%s): %d frames, %.1f s, %s, tags %s",
            index,
            reason,
            ep.frames,
            duration,
            losses.text(),
            ep.tags,
        )

    def _close_episode_ticks(self) -> None:
        """Wait (at most ``max_frame_age_ms`` past the last one's due time) for the frames of the
        episode's open ticks, then close them."""
        deadline = time.monotonic() + self.config.max_frame_age_ms / 1000.0 + 1.0 / self.config.rate_hz
        while self._sampler.recording_open:
            self._collect(force=time.monotonic() >= deadline)
            if self._sampler.recording_open:
                time.sleep(0.005)

    def _flush_pending(self, *, force: bool, wait_s: float = 0.0) -> None:
        """Align and emit the pending frames whose poses are known (``force``: wait at most ``wait_s``)."""
        for frame, recording, pose, valid in self._aligner.pop_ready(force=force, wait_s=wait_s):
            self._emit(frame, recording, pose, valid)

    def _emit(self, frame: TactileFrame, recording: bool, pose: np.ndarray | None, valid: bool) -> None:
        ep = self._episode if recording else None
        episode_frame = None
        if ep is not None:
            ep.write(frame, pose, valid)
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

    def _drain_raw(self) -> None:
        """Write the queued mocap frames to the raw stream (only during an episode)."""
        if self._episode is not None:
            self._episode.write_raw(self.config.raw_stream, self._monitor.take_raw(), self._bodies)
