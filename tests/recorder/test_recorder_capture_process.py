"""The recorder with a sensor that captures in a process of its own (``ProcessSensor``): frames come
through the shared-memory ring, and a capture process that dies ends the episode cleanly."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import cv2
import numpy as np
from recorder_fakes import FakeMocap

from hardware.capture import ProcessSensor
from unit_collect.app.recorder import TAG_SENSOR_DISCONNECTED, Recorder, RecorderConfig
from unit_collect.core.conventions import TACTILE_SHAPE, TIMESTAMP_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore


def _folder(tmp_path: Path) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(1)
    for i in range(10):
        cv2.imwrite(str(folder / f"{i:03d}.png"), rng.integers(0, 255, TACTILE_SHAPE, dtype=np.uint8))
    return folder


def test_a_killed_capture_process_ends_the_episode_and_keeps_its_frames(
    store: EpisodeStore, scenario, tmp_path: Path
) -> None:
    sensor = ProcessSensor(f"video:{_folder(tmp_path)}", rate_hz=20.0)
    with Recorder(store, sensor, FakeMocap(scenario), RecorderConfig()) as rec:
        rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=60)
        deadline = time.monotonic() + 30
        while rec.status().episode_frames < 5:
            assert time.monotonic() < deadline, rec.status()
            time.sleep(0.1)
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
