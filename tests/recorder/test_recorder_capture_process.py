"""The recorder with a sensor that captures in a process of its own (``ProcessSensor``): frames come
through the shared-memory ring, and a capture process that dies ends the episode cleanly."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from recorder_fakes import FakeMocap
from tactile_frames import write_frames

from hardware.capture import ProcessSensor
from unit_collect.app.recorder import TAG_SENSOR_DISCONNECTED, Recorder, RecorderConfig
from unit_collect.core.conventions import TIMESTAMP_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore


@contextlib.contextmanager
def _recording(
    store: EpisodeStore, scenario, folder: Path, frames: int
) -> Iterator[tuple[Recorder, ProcessSensor]]:
    """A recorder on a replayed folder through a capture process, in an episode with ``frames`` frames."""
    sensor = ProcessSensor(f"video:{folder}", rate_hz=20.0)
    with Recorder(store, sensor, FakeMocap(scenario), RecorderConfig()) as rec:
        rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=60)
        deadline = time.monotonic() + 30
        while rec.status().episode_frames < frames:
            assert time.monotonic() < deadline, rec.status()
            time.sleep(0.1)
        yield rec, sensor


def test_a_killed_capture_process_ends_the_episode_and_keeps_its_frames(
    store: EpisodeStore, scenario, tmp_path: Path
) -> None:
    with _recording(store, scenario, write_frames(tmp_path / "frames", seed=1), 5) as (rec, sensor):
        os.kill(sensor.pid, signal.SIGKILL)
        assert rec.wait(15.0), "a dead capture process ends the episode, it does not hang it"
        result = rec.last_result
        status = rec.status()
    assert result is not None and result.index == 0 and TAG_SENSOR_DISCONNECTED in result.tags
    assert status.sensor_error and "capture process exited (code -9)" in status.sensor_error
    meta = store.episode_meta(0)
    assert "capture process exited" in meta.notes
    t = store.episode(0)[TIMESTAMP_KEY]
    assert len(t) == meta.n_frames >= 5 and np.all(np.diff(t) > 0)
    assert meta.extra["recording"]["frames"] == meta.n_frames
    assert not sensor.is_connected


def test_capture_the_ticks_the_writer_and_nothing_else_ask_for_the_device_priority(
    store: EpisodeStore, scenario, tmp_path: Path, device_priority: int
) -> None:
    """hardware.priority: the capture process and the recorder's tick and writer threads run at the
    default device niceness where the system allows it (normal priority otherwise); the rest of this
    process keeps its own niceness, so a web server around the recorder is not raised with it."""
    own, expected = os.getpriority(os.PRIO_PROCESS, 0), device_priority
    with _recording(store, scenario, write_frames(tmp_path / "frames"), 3) as (rec, sensor):
        threads = {t.name: t.native_id for t in threading.enumerate()}
        assert sensor.niceness == expected
        for name in ("recorder-ticks", "recorder-writer"):
            assert os.getpriority(os.PRIO_PROCESS, threads[name]) == expected, name
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == own
        rec.stop()
