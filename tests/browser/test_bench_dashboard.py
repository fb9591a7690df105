"""`unit-collect bench dashboard --record-minutes`: the capture-under-load benchmark of
docs/benchmarks.md runs end to end and reports its figures (which are measured, never asserted here):
a real server, Chromium on the Collect page with the 3D view, a tiny pretraining job from the dashboard."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from unit_collect.app.service.bench import invalid_runs

CLI = [sys.executable, "-c", "from unit_collect.app.cli import main; main()"]


@pytest.mark.browser
@pytest.mark.slow
def test_capture_under_load_records_through_the_dashboard_and_accounts_for_every_tick(tmp_path: Path) -> None:
    out = tmp_path / "figures.json"
    cmd = [*CLI, "bench", "dashboard", "--record-minutes", "0.2", "--sim-render-size", "60x80"]
    run = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    (figures,) = json.loads(out.read_text())
    assert figures["capture"] == "process" and figures["expected_frames"] == 120
    # Every tick of the episode is a frame or a loss with its cause.
    assert set(figures["frames_lost"]) == {"sensor", "recorder", "disk"}
    assert figures["recorded_frames"] + sum(figures["frames_lost"].values()) == figures["expected_frames"]
    assert figures["viewer_connected"] is True and figures["render_size"] is not None
    assert all(start >= 0 and length > 0 for start, length in figures["invalid_runs"])
    assert figures["load"] == "tiny pretraining job from the dashboard"
    assert figures["job_state"] in {"queued", "running"}, figures  # launched, still going
    assert "dashboard recording (process capture" in run.stdout


def test_invalid_runs_are_the_longest_stretches_without_a_pose_in_seconds() -> None:
    valid = np.array([1, 1, 0, 0, 0, 1, 0, 1, 1, 0, 0], bool)
    t = 100.0 + np.arange(11) * 0.1
    assert invalid_runs(valid, t) == [(0.2, 0.3), (0.9, 0.2), (0.6, 0.1)]
    assert invalid_runs(valid, t, most=1) == [(0.2, 0.3)]
    assert invalid_runs(np.ones(5, bool), t[:5]) == []
