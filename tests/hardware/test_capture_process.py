"""Capture in a process of its own: the shared-memory ring, a real capture process, its faults.

The capture processes here replay image folders (``video:PATH``, the real frame path) or run the
simulated Mini at a small render size, so they start in a second or two.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from tactile_frames import write_frames

from hardware.capture import FrameRing, ProcessSensor
from hardware.capture.ring import shm_dir
from hardware.errors import DeviceDisconnected, DeviceNotFound, ReadTimeout, SensorSpecError
from hardware.sensor import TactileFrame, TactileSensor
from unit_collect.core.conventions import TACTILE_SHAPE


def _frame(i: int, *, shear: bool = False) -> TactileFrame:
    image = np.full(TACTILE_SHAPE, i % 256, np.uint8)
    return TactileFrame(
        image,
        1000.0 + i,
        i,
        np.full((7, 9, 2), i, np.float32) if shear else None,
        np.arange(7, dtype=np.float64) + i if shear else None,
    )


def _until(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


@pytest.fixture
def frames_folder(tmp_path: Path) -> Path:
    return write_frames(tmp_path / "frames")


def _rings() -> set[str]:
    return {p.name for p in shm_dir().glob("unit-collect-ring-*")}


def test_ring_hands_frames_across_two_mappings() -> None:
    writer = FrameRing.create(4)
    reader = FrameRing.attach(writer.path)
    writer.unlink()  # both are mapped: the name is gone, the memory stays
    assert not writer.path.exists()
    try:
        assert reader.latest() is None and reader.since(-1) == [] and reader.count == 0
        for i in range(3):
            writer.write(_frame(i, shear=i == 1))
        got = reader.since(-1)
        assert [f.index for f in got] == [0, 1, 2] and reader.since(1)[0].index == 2
        assert got[1].shear is not None and got[1].shear[0, 0, 0] == 1 and got[1].true_pose[0] == 1.0
        assert got[0].shear is None and got[0].true_pose is None  # flags say what a frame carries
        assert np.array_equal(got[2].image, _frame(2).image) and got[2].timestamp == 1002.0
        for i in range(3, 10):  # wraps around: only the newest 4 are held
            writer.write(_frame(i))
        assert [f.index for f in reader.since(-1)] == [6, 7, 8, 9]
        assert reader.latest().index == 9 and reader.count == 10
        writer.set_info({"info": {"spec": "x"}, "stats": {"frames": 3}})
        assert reader.info() == (1, {"info": {"spec": "x"}, "stats": {"frames": 3}})
        writer.beat(1234.5, os.getpid())
        writer.set_error("gave up")
        assert reader.heartbeat == 1234.5 and reader.error == "gave up"
    finally:
        reader.close()
        writer.close()


def test_a_file_that_is_not_a_ring_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "junk"
    path.write_bytes(b"\0" * 8192)
    with pytest.raises(ValueError, match="not a frame ring"):
        FrameRing.attach(path)


def test_process_sensor_keeps_the_sensor_contract(frames_folder: Path) -> None:
    before = _rings()
    sensor = ProcessSensor(f"video:{frames_folder}", rate_hz=10.0)
    assert isinstance(sensor, TactileSensor) and not sensor.is_connected
    assert sensor.info.kind == "video" and sensor.info.rate_hz == 10.0  # before connecting: as configured
    with sensor:
        assert sensor.is_connected and sensor.pid != os.getpid()
        assert _rings() == before, "the ring's name is unlinked once both processes map it"
        first = sensor.read(timeout_ms=5000)
        second = sensor.read(timeout_ms=5000)
        assert second.index > first.index and first.image.shape == TACTILE_SHAPE
        assert _until(lambda: len(sensor.read_since(-1)) >= 5, 10.0)
        held = sensor.read_since(-1)
        assert [f.index for f in held] == list(range(held[0].index, held[-1].index + 1))
        assert np.all(np.diff([f.timestamp for f in held]) > 0)
        latest = sensor.read_latest(max_age_ms=2000)
        assert latest.index >= held[-1].index
        assert sensor.info.settings["frames"] == 10  # read back from the capture process
        assert sensor.stats().frames >= 5
    assert not sensor.is_connected
    with pytest.raises(DeviceDisconnected, match="not connected"):
        sensor.read_latest()


def test_a_killed_capture_process_is_a_disconnected_sensor_not_a_hang(frames_folder: Path) -> None:
    sensor = ProcessSensor(f"video:{frames_folder}", rate_hz=10.0)
    with sensor:
        sensor.read(timeout_ms=5000)
        os.kill(sensor.pid, signal.SIGKILL)
        assert _until(lambda: not sensor.is_connected, 5.0)
        t0 = time.monotonic()
        with pytest.raises(DeviceDisconnected, match=r"capture process exited \(code -9\)"):
            sensor.read(timeout_ms=5000)
        assert time.monotonic() - t0 < 3.0, "said at once, not after the 5 s read time-out"
        with pytest.raises(DeviceDisconnected):
            sensor.read_since(-1)


def test_connect_errors_come_back_from_the_capture_process(tmp_path: Path) -> None:
    with pytest.raises(SensorSpecError, match="video: needs a path"):
        ProcessSensor("video:")  # checked in this process, before anything starts
    sensor = ProcessSensor(f"video:{tmp_path / 'missing'}")
    with pytest.raises(DeviceNotFound, match="missing"):
        sensor.connect()
    assert not sensor.is_connected


# A parent that starts a device process, prints its pid and waits: SIGKILLed by the test.
_PARENTS = {
    "capture": """
import sys, time
from hardware.capture import ProcessSensor
sensor = ProcessSensor(sys.argv[1], rate_hz=10.0)
sensor.connect()
sensor.read(timeout_ms=5000)
print(sensor.pid, flush=True)
time.sleep(600)
""",
    "sim-motive": """
import time
from hardware.mocap import open_mocap
mocap = open_mocap("sim", bodies=["sensor", "usb_plug"], process=True)
mocap.connect()
mocap.wait_frame(30.0)
print(mocap.sim_server.pid, flush=True)
time.sleep(600)
""",
}


@pytest.mark.parametrize("kind", sorted(_PARENTS))
def test_a_device_process_never_outlives_a_killed_parent(frames_folder: Path, kind: str) -> None:
    """The capture process (and the simulated Motive's) ends when the recording process is SIGKILLed."""
    before = _rings()
    parent = subprocess.Popen(
        [sys.executable, "-c", _PARENTS[kind], f"video:{frames_folder}"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        os.kill(child, 0)  # it runs
        parent.kill()  # SIGKILL: no atexit, no finally, nothing of the parent's runs
        parent.wait(10)

        def gone() -> bool:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                return True
            try:  # re-parented, so not our zombie to reap: read its state
                return Path(f"/proc/{child}/stat").read_text().split()[2] == "Z"
            except OSError:
                return True

        assert _until(gone, 15.0), f"{kind} process {child} outlived its killed parent"
        assert _rings() == before, "no ring left behind in shared memory"
    finally:
        parent.kill()


def test_the_simulator_renders_in_its_process_on_the_scenario_grid() -> None:
    from hardware.sim import Scenario

    scenario = Scenario("usb_plug", seed=2, motion="pose", start_time=time.time())
    sensor = ProcessSensor("sim", scenario_config=scenario.config, render_size=(60, 80), disk_cache=False)
    with sensor:
        assert _until(lambda: len(sensor.read_since(-1)) >= 3, 60.0)
        frames = sensor.read_since(-1)
    k = (np.array([f.timestamp for f in frames]) - scenario.config.start_time) * 10.0
    assert np.allclose(k, np.round(k), atol=1e-6), "frames are stamped on the 10 Hz scenario grid"
    truth = scenario.relative_pose(np.array([f.timestamp for f in frames]))
    assert np.abs(np.stack([f.true_pose for f in frames]) - truth).max() < 1e-9
    assert all(f.shear is not None and f.image.shape == TACTILE_SHAPE for f in frames)


def test_read_times_out_without_frames(tmp_path: Path) -> None:
    folder = tmp_path / "one"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), np.zeros(TACTILE_SHAPE, np.uint8))
    with ProcessSensor(f"video:{folder}", rate_hz=10.0, loop=False) as sensor:
        sensor.read(timeout_ms=5000)
        with pytest.raises(ReadTimeout, match="no new frame within 300 ms"):
            sensor.read(timeout_ms=300)
