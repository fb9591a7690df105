"""The tactile sensor contract: one frame type, one base class, one way to open a sensor by name.

Every source (the real GelSight Mini, a ``video:PATH`` replay, the simulated Mini) is a
:class:`TactileSensor`::

    with open_sensor("gelsight:2BKRPJ8R") as sensor:      # or "sim", "sim:usb_plug", "video:/data/run1"
        frame = sensor.read(timeout_ms=500)                 # the next new frame (blocks)
        frame = sensor.read_latest(max_age_ms=200)          # the newest frame, no wait
        frames = sensor.read_since(frame.index)             # every frame held since, no wait (recorder ticks)
        frame = await sensor.async_read(timeout_ms=500)     # read() for asyncio code (the service)
        sensor.info.settings                                # camera settings as read back from the device

A background thread captures continuously from :meth:`TactileSensor.connect` on, timestamping each
frame right after the grab (host epoch seconds). When the device fails (unplugged, read time-out,
frozen stream) the thread logs it and reconnects; if that fails the error is kept and raised by the
next read. The spec's scheme picks the backend from :data:`hardware.registry.SENSORS` (this contract
imports none of them). Frames are :class:`TactileFrame`: ``image`` ``(240, 320, 3)`` uint8 BGR,
``timestamp``, ``index``, ``shear`` ``(7, 9, 2)`` float32 px or ``None``, ``true_pose`` ``(7,)``
``T_sensor_object`` (simulator only) or ``None``.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field

from hardware.errors import DeviceDisconnected, FrozenStream, HardwareError, ReadTimeout, SensorSpecError
from hardware.registry import SENSORS, resolve
from unit_collect.core.conventions import TACTILE_SHAPE

log = logging.getLogger(__name__)

SensorKind = Literal["gelsight", "video", "sim"]
#: The sensor spec forms, from the backend registry (``hardware.registry.SENSORS``).
SPEC_FORMS = SENSORS.forms


@dataclass(frozen=True, eq=False)
class TactileFrame:
    """One tactile frame, as every source delivers it."""

    image: np.ndarray  # (240, 320, 3) uint8 BGR
    timestamp: float  # host epoch seconds, taken right after the grab
    index: int  # 0, 1, 2, ... since connect (counts every captured frame)
    shear: np.ndarray | None = None  # (7, 9, 2) float32 marker displacement in px at 240x320
    true_pose: np.ndarray | None = None  # (7,) T_sensor_object from the simulator, metres + xyzw


class SensorInfo(BaseModel):
    """What a sensor is and how it is set up; recorded in each episode's metadata."""

    spec: str = Field(description="the spec that opens it again, e.g. 'gelsight:2BKRPJ8R'")
    kind: SensorKind
    name: str = Field(description="device name, e.g. 'GelSight Mini R0B 2BKR-PJ8R'")
    serial: str = Field(description="serial number ('sim' for the simulator)")
    device: str | None = Field(None, description="device node or file, e.g. /dev/video2")
    raw_size: tuple[int, int] | None = Field(None, description="(width, height) of the raw frames")
    output_shape: tuple[int, int, int] = TACTILE_SHAPE
    crop: str | None = Field(None, description="crop applied to raw frames, e.g. '1/7 per side'")
    rate_hz: float | None = Field(None, description="nominal frame rate")
    settings: dict[str, Any] = Field(default_factory=dict, description="camera settings read back")
    markers: bool = Field(False, description="frames carry marker shear")


class SensorStats(BaseModel):
    """Counters of the capture thread."""

    frames: int = 0
    rate_hz: float = 0.0  # measured over the last ~2 s
    reconnects: int = 0
    errors: int = 0
    last_error: str | None = None
    last_frame_age_s: float | None = None


class TactileSensor(abc.ABC):
    """Base class: background capture thread, frame hand-off, reconnects.

    Subclasses implement :meth:`_open`, :meth:`_close`, :meth:`_grab` and :attr:`info`. ``_grab``
    blocks until one frame is captured and returns it (without ``index``); it raises a
    :class:`~hardware.errors.HardwareError` when the device fails.
    """

    FAILURE_WINDOW_S = 30.0
    #: Frames kept for :meth:`read_since` (a tick that ran late takes the frames it missed from here).
    HISTORY = 32

    def __init__(self, *, reconnect_attempts: int = 3, reconnect_delay_s: float = 0.5) -> None:
        self.reconnect_attempts = reconnect_attempts
        self.reconnect_delay_s = reconnect_delay_s
        self._cond = threading.Condition()
        self._latest: TactileFrame | None = None
        self._history: collections.deque[TactileFrame] = collections.deque(maxlen=self.HISTORY)
        self._last_read_index = -1
        self._error: HardwareError | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stats = SensorStats()
        self._recent: list[float] = []
        self._failures: list[float] = []  # monotonic times of recent device failures

    # --- to implement -----------------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def info(self) -> SensorInfo:
        """What this sensor is and its settings (after connect: as read back from the device)."""

    @abc.abstractmethod
    def _open(self) -> None:
        """Open the device (called by connect and on each reconnect)."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release the device; must be safe to call when it is not open."""

    @abc.abstractmethod
    def _grab(self) -> TactileFrame:
        """Capture one frame (blocking); ``index`` is filled in by the base class."""

    # --- public API -------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        """True while the capture thread runs and the device has not failed for good."""
        return self._thread is not None and self._thread.is_alive() and self._error is None

    def connect(self) -> None:
        """Open the device and start capturing (raises ``DeviceNotFound`` etc. right away)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._open()
        self._stop.clear()
        self._error = None
        self._thread = threading.Thread(target=self._run, name=f"capture-{type(self).__name__}", daemon=True)
        self._thread.start()
        log.info("connected %s", self.info.spec)

    def disconnect(self) -> None:
        """Stop capturing and release the device (safe to call twice)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close()
        with self._cond:
            self._cond.notify_all()

    def read(self, timeout_ms: float = 1000.0) -> TactileFrame:
        """The next frame not yet returned by ``read`` (blocks up to ``timeout_ms``)."""
        deadline = time.monotonic() + timeout_ms / 1000.0
        with self._cond:
            while True:
                self._raise_if_failed()
                frame = self._latest
                if frame is not None and frame.index > self._last_read_index:
                    self._last_read_index = frame.index
                    return frame
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ReadTimeout(
                        f"{self._name()}: no new frame within {timeout_ms:.0f} ms "
                        f"({self._stats.frames} frames so far); is the sensor streaming?"
                    )
                self._cond.wait(left)

    async def async_read(self, timeout_ms: float = 1000.0) -> TactileFrame:
        """:meth:`read` for asyncio code: waits in a worker thread, never blocks the event loop."""
        return await asyncio.to_thread(self.read, timeout_ms)

    def read_latest(self, max_age_ms: float = 500.0) -> TactileFrame:
        """The newest frame without waiting; raises ``ReadTimeout`` if none is younger than ``max_age_ms``."""
        with self._cond:
            self._raise_if_failed()
            frame = self._latest
        if frame is None:
            raise ReadTimeout(f"{self._name()}: no frame captured yet")
        age_ms = (time.time() - frame.timestamp) * 1000.0
        if age_ms > max_age_ms:
            raise ReadTimeout(
                f"{self._name()}: newest frame is {age_ms:.0f} ms old (limit {max_age_ms:.0f} ms)"
            )
        return frame

    def read_since(self, after_index: int) -> list[TactileFrame]:
        """The frames captured after frame ``after_index`` that are still held (oldest first, no wait;
        at most :attr:`HISTORY`); raises like :meth:`read_latest` when the device failed."""
        with self._cond:
            self._raise_if_failed()
            return [f for f in self._history if f.index > after_index]

    def stats(self) -> SensorStats:
        """Capture counters (frames, measured rate, reconnects, errors)."""
        with self._cond:
            s = self._stats.model_copy()
            if self._latest is not None:
                s.last_frame_age_s = time.time() - self._latest.timestamp
        return s

    def __enter__(self) -> TactileSensor:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # --- capture thread ---------------------------------------------------------------------------
    def _name(self) -> str:
        try:
            return self.info.spec
        except Exception:  # info of a half-open device must not hide the real error
            return type(self).__name__

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        index = 0
        while not self._stop.is_set():
            try:
                frame = self._grab()
            except HardwareError as exc:
                if self._stop.is_set():
                    break
                if not self._reconnect(exc):
                    break
                continue
            except Exception as exc:  # a bug must not leave readers waiting on a dead thread
                log.exception("%s: capture thread failed", self._name())
                with self._cond:
                    self._error = DeviceDisconnected(f"{self._name()}: capture failed: {exc!r}")
                    self._cond.notify_all()
                break
            frame = TactileFrame(frame.image, frame.timestamp, index, frame.shear, frame.true_pose)
            index += 1
            with self._cond:
                self._latest = frame
                self._history.append(frame)
                self._stats.frames += 1
                self._recent.append(frame.timestamp)
                cut = frame.timestamp - 2.0
                while self._recent and self._recent[0] < cut:
                    self._recent.pop(0)
                if len(self._recent) > 1:
                    span = self._recent[-1] - self._recent[0]
                    self._stats.rate_hz = (len(self._recent) - 1) / span if span > 0 else 0.0
                self._cond.notify_all()

    def _reconnect(self, exc: HardwareError) -> bool:
        """Reopen the device after ``exc``; False (and the error kept for readers) when it stays away.

        A device that keeps failing (more than ``reconnect_attempts`` failures within
        ``FAILURE_WINDOW_S``, e.g. a stream that freezes again right after each reopen) is given up too.
        """
        now = time.monotonic()
        with self._cond:
            self._stats.errors += 1
            self._stats.last_error = str(exc)
            self._failures = [t for t in self._failures if now - t < self.FAILURE_WINDOW_S] + [now]
            repeated = len(self._failures) > self.reconnect_attempts
        if repeated:
            return self._give_up(exc, f"failed {len(self._failures)} times in {self.FAILURE_WINDOW_S:.0f} s")
        for attempt in range(1, self.reconnect_attempts + 1):
            log.warning(
                "%s: %s; reconnecting (attempt %d/%d)", self._name(), exc, attempt, self.reconnect_attempts
            )
            self._close()
            if self._stop.wait(self.reconnect_delay_s):
                return False
            try:
                self._open()
            except HardwareError as again:
                exc = again
                continue
            with self._cond:
                self._stats.reconnects += 1
            log.warning("%s: reconnected after %s", self._name(), type(exc).__name__)
            return True
        return self._give_up(exc, f"{self.reconnect_attempts} reconnect attempts failed")

    def _give_up(self, exc: HardwareError, why: str) -> bool:
        error = DeviceDisconnected(
            f"{self._name()}: gave up ({why}; last error {type(exc).__name__}: {exc}); "
            "check the cable and run `unit-collect devices`"
        )
        log.error("%s", error)
        with self._cond:
            self._error = error
            self._cond.notify_all()
        return False


class FrozenDetector:
    """Flags a stream that keeps delivering the same image (a stuck UVC stream does exactly that)."""

    def __init__(self, frozen_after_s: float = 2.0) -> None:
        self.frozen_after_s = frozen_after_s
        self._signature: bytes | None = None
        self._since = 0.0

    def check(self, image: np.ndarray, timestamp: float, name: str) -> None:
        """Raise :class:`~hardware.errors.FrozenStream` if ``image`` is unchanged for ``frozen_after_s``."""
        signature = image[::8, ::8].tobytes()  # sensor noise changes real frames in every pixel block
        if signature != self._signature:
            self._signature = signature
            self._since = timestamp
            return
        if timestamp - self._since > self.frozen_after_s:
            self._signature = None
            raise FrozenStream(
                f"{name}: identical frames for {timestamp - self._since:.1f} s: the stream is frozen"
            )

    def reset(self) -> None:
        """Forget the last image (after a reconnect)."""
        self._signature = None


def open_sensor(spec: str, **options: Any) -> TactileSensor:
    """The sensor named by ``spec`` (not yet connected), from the backend registry.

    Specs: ``sim`` (ball), ``sim:OBJECT`` (an object of :data:`hardware.sim.OBJECT_NAMES`),
    ``gelsight`` (the only Mini attached), ``gelsight:SERIAL``, ``video:PATH`` (video file or image
    folder), and any scheme registered in :data:`hardware.registry.SENSORS`. ``options`` go to the
    source's constructor, e.g. ``scenario=`` or ``rate_hz=`` for the simulator, ``rate_hz=``/``loop=`` for
    video, ``exposure=``/``crop=`` for the GelSight Mini. Raises ``SensorSpecError`` naming the forms.
    """
    sensor = SENSORS.open(spec, **options)
    if not isinstance(sensor, TactileSensor):
        raise TypeError(f"the {spec!r} backend made a {type(sensor).__name__}, not a TactileSensor")
    return sensor


@dataclass(frozen=True)
class DeviceRoots:
    """Where this machine lists its video devices (injectable, so tests use a fake tree)."""

    sysfs: str = "/sys/class/video4linux"
    by_id: str = "/dev/v4l/by-id"
    dev: str = "/dev"


def find_sensors(
    *,
    include_sim: bool = True,
    sysfs_root: str = "/sys/class/video4linux",
    by_id_root: str = "/dev/v4l/by-id",
    dev_root: str = "/dev",
) -> list[SensorInfo]:
    """The sensors attached to this machine, from every registered backend's finder (GelSight Minis,
    and the simulator, which is always there unless ``include_sim`` is false)."""
    roots = DeviceRoots(sysfs_root, by_id_root, dev_root)
    found: list[SensorInfo] = []
    for backend in SENSORS.backends():
        if backend.find is not None and (include_sim or backend.scheme != "sim"):
            found += resolve(backend.find)(roots)
    return sorted(found, key=lambda info: info.kind == "sim")  # real devices first


__all__ = [
    "SPEC_FORMS",
    "DeviceRoots",
    "FrozenDetector",
    "SensorInfo",
    "SensorKind",
    "SensorSpecError",
    "SensorStats",
    "TactileFrame",
    "TactileSensor",
    "find_sensors",
    "open_sensor",
]
