"""End to end: `unit-collect record` in a subprocess, simulated Mini + simulated Motive over real UDP."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tactile_frames import write_frames

from unit_collect.core import geometry as g
from unit_collect.core.conventions import POSE6D_KEY, POSE_VALID_KEY, TIMESTAMP_KEY, TRUE_POSE6D_KEY
from unit_collect.core.store import EpisodeStore

CLI = str(Path(sys.executable).with_name("unit-collect"))
# taxim at quarter resolution keeps the simulated Mini at 10 Hz on a shared 2-core machine.
SIM = ["--sensor", "sim", "--mocap", "sim", "--sim-render-size", "60x80"]


def test_record_writes_aligned_episode_and_raw_mocap(tmp_path: Path) -> None:
    dataset = tmp_path / "plug"
    run = subprocess.run(
        [CLI, "record", str(dataset), "--object", "usb_plug", "--duration", "3", "--seed", "4", *SIM],
        capture_output=True,
        text=True,
        timeout=900,  # a minute on a quiet host (the simulator's start-up); a loaded one takes longer
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert "recording |" in run.stdout and "mocap ok" in run.stdout  # the health line
    assert "episode 0 committed" in run.stdout
    store = EpisodeStore.open(dataset)
    assert store.n_episodes == 1
    ep, meta = store.episode(0), store.episode_meta(0)
    stats = meta.extra["recording"]
    # Every one of the 30 ticks either wrote a new frame or was counted as dropped.
    assert stats["frames"] + stats["dropped_frames"] == 30
    # Drop rates are measured by `unit-collect bench capture`; here only a gross loss fails (a starved
    # host, e.g. a loaded CI runner, makes taxim miss ticks: 16 of 30 kept was seen on one).
    assert len(ep) == stats["frames"] >= 10
    assert meta.object == "usb_plug" and meta.sensor_serial == "sim"
    assert np.all(np.diff(ep[TIMESTAMP_KEY]) > 0)
    valid = ep[POSE_VALID_KEY]
    # Frames have poses; on a starved host mocap samples arrive past max_gap and those frames are marked
    # invalid (a third valid was seen at load 11; rates under load: `unit-collect bench capture --hogs 2`).
    # What is under test is that the valid ones are aligned with the truth.
    assert valid.sum() >= 3
    pose = ep[POSE6D_KEY][valid].astype(np.float64)
    truth = ep[TRUE_POSE6D_KEY][valid].astype(np.float64)
    assert np.linalg.norm(pose[:, :3] - truth[:, :3], axis=1).max() < 1e-3  # 1 mm
    assert g.quat_angle(pose[:, 3:], truth[:, 3:]).max() < 0.01  # rad
    raw = store.raw("mocap", 0)
    t_raw = raw[TIMESTAMP_KEY]
    # The camera clock: frame numbers over exposure time (frames a starved client dropped do not count).
    numbers = raw["frame_number"].astype(np.float64)
    assert abs((numbers[-1] - numbers[0]) / (t_raw[-1] - t_raw[0]) - 120) < 6
    assert set(raw) >= {"sensor_pose", "usb_plug_pose", "sensor_valid", "usb_plug_valid", "frame_number"}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_ends_the_episode_cleanly(tmp_path: Path, sig: signal.Signals) -> None:
    """A replayed image folder (the real frame path, no taxim start-up) with the simulated Motive."""
    frames = write_frames(tmp_path / "frames")
    dataset = tmp_path / "plug"
    cmd = [CLI, "record", str(dataset), "--object", "usb_plug", "--duration", "60", "--health-every", "0.3"]
    cmd += ["--sensor", f"video:{frames}", "--mocap", "sim"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if line.startswith("recording |") and " 0 frames" not in line:
                break
            if not line and proc.poll() is not None:
                break
        time.sleep(0.5)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    out = "".join(lines) + out
    assert f"interrupted ({sig.name})" in out and "episode 0 committed" in out
    store = EpisodeStore.open(dataset)
    assert store.n_episodes == 1 and store.verify().ok
    meta = store.episode_meta(0)
    assert meta.n_frames is not None and 1 <= meta.n_frames < 100
    assert TRUE_POSE6D_KEY not in store.keys  # real-sensor path: no simulator truth
    # The simulated Motive streamed into the episode's raw stream (on a starved host its samples can all
    # come later than max_gap after the frames, leaving no frame with a valid pose: not under test here).
    assert len(store.raw("mocap", 0)[TIMESTAMP_KEY]) > 10


@pytest.mark.slow
def test_bench_capture_runs_and_reports_its_figures(tmp_path: Path) -> None:
    """A smoke run of the benchmark's recording part (figures are measured, never asserted here). The
    --json file's folder does not exist yet: it is made before the run, so the figures are not lost."""
    out = tmp_path / "out dir" / "bench.json"
    cmd = [CLI, "bench", "capture", "--minutes", "0.02", "--warmup", "1", "--no-decode", "--no-parse"]
    cmd += ["--json", str(out)]
    run = subprocess.run([*cmd, "--sim-render-size", "60x80"], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "alignment vs truth" in run.stdout and "as time:" in run.stdout
    figures = json.loads(out.read_text())["recording"]
    assert figures["ticks"] == 12 and figures["frames"] + figures["frames_lost"] == 12
    assert set(figures["time_error_ms"]) == {"p50", "p99", "max"}
    assert 0 < figures["cpu_fraction_of_one_core"] < 2.5
