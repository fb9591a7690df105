"""The TactileSensor contract: open_sensor specs, read/read_latest/async_read, the capture thread."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from hardware.errors import DeviceDisconnected, ReadTimeout
from hardware.sensor import SensorInfo, SensorSpecError, TactileFrame, TactileSensor, open_sensor
from hardware.sim import UnknownObject
from hardware.sim.sensor import SimSensor
from hardware.video import VideoSensor


class CountingSensor(TactileSensor):
    """Frames at ``fps`` whose pixels hold their number; ``broken`` makes the grab raise a bug."""

    def __init__(self, fps: float = 50.0) -> None:
        super().__init__(reconnect_attempts=1, reconnect_delay_s=0.01)
        self.fps = fps
        self.broken = False
        self.n = 0

    @property
    def info(self) -> SensorInfo:
        return SensorInfo(spec="counting", kind="sim", name="counting", serial="c", rate_hz=self.fps)

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _grab(self) -> TactileFrame:
        time.sleep(1.0 / self.fps)
        if self.broken:
            raise ZeroDivisionError("bug in a driver")
        self.n += 1
        return TactileFrame(np.full((240, 320, 3), self.n % 256, np.uint8), time.time(), 0)


def test_read_returns_each_frame_once_and_in_order() -> None:
    with CountingSensor() as s:
        frames = [s.read(timeout_ms=1000) for _ in range(5)]
        assert s.is_connected
    assert [f.index for f in frames] == sorted({f.index for f in frames})
    assert np.all(np.diff([f.timestamp for f in frames]) > 0)
    assert not s.is_connected


def test_read_latest_and_max_age() -> None:
    s = CountingSensor(fps=20)
    with pytest.raises(ReadTimeout, match="no frame captured yet"):
        s.read_latest()
    with s:
        first = s.read(timeout_ms=1000)
        latest = s.read_latest(max_age_ms=500)
        assert latest.index >= first.index
        s.disconnect()  # frames stop; the last one ages
        time.sleep(0.15)
        with pytest.raises(ReadTimeout, match="ms old"):
            s.read_latest(max_age_ms=50)
    stats = s.stats()
    assert stats.frames >= 1 and stats.rate_hz > 0


def test_async_read_does_not_block_the_loop() -> None:
    async def main(sensor: TactileSensor) -> tuple[TactileFrame, int]:
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0.005)

        task = asyncio.create_task(ticker())
        frame = await sensor.async_read(timeout_ms=2000)
        task.cancel()
        return frame, ticks

    with CountingSensor(fps=10) as s:
        frame, ticks = asyncio.run(main(s))
    assert frame.image.shape == (240, 320, 3) and ticks >= 2


def test_a_driver_bug_ends_capture_with_a_clear_error() -> None:
    s = CountingSensor()
    with s:
        s.read(timeout_ms=1000)
        s.broken = True
        with pytest.raises(DeviceDisconnected, match="capture failed: ZeroDivisionError"):
            for _ in range(100):
                s.read(timeout_ms=1000)


def test_open_sensor_specs(tmp_path) -> None:
    assert isinstance(open_sensor("sim"), SimSensor)
    sensor = open_sensor("sim:usb_plug", motion="pose", seed=4)
    assert sensor.scenario.config.object_name == "usb_plug" and sensor.scenario.config.seed == 4
    assert isinstance(open_sensor(f"video:{tmp_path}"), VideoSensor)
    with pytest.raises(SensorSpecError, match="sim, sim:OBJECT, gelsight, gelsight:SERIAL, video:PATH"):
        open_sensor("kinect")
    with pytest.raises(SensorSpecError, match="video: needs a path"):
        open_sensor("video:")
    with pytest.raises(UnknownObject, match="known objects: ball, allen_key, usb_plug"):
        open_sensor("sim:teapot")
