"""Fakes for the recorder tests: a tactile sensor and a mocap source driven by one simulated scenario.

They stand in for hardware that is not attached (a GelSight Mini, a Motive PC). They behave like the
real drivers at their boundary: the sensor captures on its own thread at its own rate and
``read_latest`` returns the newest frame; the mocap source calls its listeners from its own thread at
120 Hz with host-clock exposure times. Both can be told to fail the ways real devices fail.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from hardware.errors import DeviceDisconnected, DeviceNotFound
from hardware.mocap import MocapFrame, MocapSource, MocapStats, RigidBodySample
from hardware.sensor import SensorInfo, TactileFrame, TactileSensor
from hardware.sim.scenario import Scenario
from unit_collect.core.conventions import TACTILE_SHAPE


class FakeSensor(TactileSensor):
    """A sensor grabbing at ``fps`` on the real base class's capture thread, with the scenario's truth.

    Frames are stamped on the sensor's own frame clock (``t0 + k / fps``, as a camera's exposure), and
    the truth is computed a second of frames at a time (the scenario is vectorised; one call per frame
    would cost a loaded host more than the frame period). ``unplug()`` makes the device vanish: the grab
    fails and reopening fails, as with a pulled cable.
    """

    def __init__(self, scenario: Scenario, fps: float = 25.0) -> None:
        super().__init__(reconnect_attempts=1, reconnect_delay_s=0.05)
        self.scenario = scenario
        self.fps = fps
        self._unplugged = threading.Event()
        self._truth = _Truth(scenario.relative_pose, fps)
        self._k = 0
        self._t0 = 0.0

    @property
    def info(self) -> SensorInfo:
        return SensorInfo(spec="fake", kind="sim", name="fake Mini", serial="fake", rate_hz=self.fps)

    def unplug(self) -> None:
        self._unplugged.set()

    def _open(self) -> None:
        if self._unplugged.is_set():
            raise DeviceNotFound("fake Mini: no such device")
        self._t0, self._k = time.time(), 0

    def _close(self) -> None:
        pass

    def _grab(self) -> TactileFrame:
        self._k += 1
        t = self._t0 + self._k / self.fps
        time.sleep(max(0.0, t - time.time()))
        if self._unplugged.is_set():
            raise DeviceDisconnected("fake Mini: device unplugged")
        image = np.full(TACTILE_SHAPE, int(t * 100) % 256, dtype=np.uint8)
        return TactileFrame(image, t, 0, None, self._truth(self._t0, self._k))


class _Truth:
    """``fn(t0 + k / rate)`` for k = 0, 1, 2, ..., computed a second of ``k`` at a time."""

    def __init__(self, fn, rate: float) -> None:
        self.fn = fn
        self.rate = rate
        self._first = 0
        self._values: np.ndarray | tuple[np.ndarray, ...] | None = None
        self._t0: float | None = None

    def __call__(self, t0: float, k: int):
        n = max(1, round(self.rate))
        if self._t0 != t0 or self._values is None or not self._first <= k < self._first + n:
            self._t0, self._first = t0, k
            self._values = self.fn(t0 + (k + np.arange(n)) / self.rate)
        i = k - self._first
        if isinstance(self._values, tuple):
            return tuple(v[i] for v in self._values)
        return self._values[i]


class FakeMocap(MocapSource):
    """Frames at ``rate_hz`` from the scenario; ``silent`` stops them, ``restart()`` resets numbering."""

    def __init__(
        self, scenario: Scenario, rate_hz: float = 120.0, bodies: tuple[str, ...] = ("sensor", "usb_plug")
    ):
        super().__init__()
        self.scenario = scenario
        self.rate_hz = rate_hz
        self.names = list(bodies)
        self.silent = False
        self.untracked: set[str] = set()
        self.frames = 0
        self._number = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._latest: MocapFrame | None = None

    def connect(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._thread = None

    @property
    def is_connected(self) -> bool:
        return self._thread is not None

    @property
    def rigid_bodies(self) -> list[str]:
        return list(self.names)

    def restart(self) -> None:
        self._number = 0

    def stats(self) -> MocapStats:
        return MocapStats(
            source="fake",
            connected=self.is_connected,
            rate_hz=0.0 if self.silent else self.rate_hz,
            frames=self.frames,
            silent=self.silent,
        )

    def wait_frame(self, timeout_s: float = 1.0) -> MocapFrame:
        raise NotImplementedError("not used by the recorder")

    @property
    def latest(self) -> MocapFrame | None:
        return self._latest

    def _run(self) -> None:
        k = 0
        t0, wall0 = time.monotonic(), time.time()
        truth = _Truth(self.scenario.world_poses, self.rate_hz)
        while not self._stop.wait(max(0.0, t0 + k / self.rate_hz - time.monotonic())):
            # Cameras expose on their own schedule even when this thread runs late (a loaded host).
            t = wall0 + k / self.rate_hz - 0.002
            world_sensor, world_object = truth(wall0 - 0.002, k)
            k += 1
            if self.silent:
                continue
            poses = {"sensor": world_sensor, "usb_plug": world_object}
            bodies = {
                name: RigidBodySample(np.full(7, np.nan), False)
                if name in self.untracked
                else RigidBodySample(poses[name], True)
                for name in self.names
                if name in poses
            }
            self._number += 1
            self.frames += 1
            frame = MocapFrame(self._number, t, time.time(), bodies)
            self._latest = frame
            for fn in self._listeners_snapshot():
                fn(frame)
