"""First impression: the server answers while the devices start, `unit-collect demo` serves at once and
writes its dataset in the background with progress, repeated warnings do not flood the log, exports."""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from fastapi.testclient import TestClient

from unit_collect.app.cli.demo import PROGRESS_FILE, needs_demo_dataset
from unit_collect.app.service.launch import URL_LINE
from unit_collect.app.service.logs import RepeatLimit
from unit_collect.core.store import EpisodeStore


def test_health_shows_background_progress(client: TestClient, data_dir: Path) -> None:
    folder = data_dir / ".progress"
    folder.mkdir(exist_ok=True)
    (folder / "x.json").write_text(
        json.dumps({"title": "Writing x", "done": 2, "total": 6, "detail": "ep 2"})
    )
    (folder / "done.json").write_text(json.dumps({"title": "finished", "done": 3, "total": 3}))
    (folder / "garbled.json").write_text("{not json")
    try:
        tasks = client.get("/api/health").json()["tasks"]
    finally:
        for name in ("x.json", "done.json", "garbled.json"):
            (folder / name).unlink()
    assert tasks == [{"title": "Writing x", "done": 2, "total": 6, "detail": "ep 2"}]


def test_demo_dataset_is_written_when_only_the_rigs_own_dataset_is_there(tmp_path: Path) -> None:
    assert needs_demo_dataset(tmp_path)
    EpisodeStore.create(tmp_path / "datasets" / "default").close()
    assert needs_demo_dataset(tmp_path)  # the rig's empty dataset from a first start does not count
    EpisodeStore.create(tmp_path / "datasets" / "mine").close()
    assert not needs_demo_dataset(tmp_path)  # the user's own data: leave it alone
    (tmp_path / ".progress").mkdir()
    (tmp_path / ".progress" / PROGRESS_FILE).write_text("{}")
    assert needs_demo_dataset(tmp_path)  # an interrupted first demo: finish it
    EpisodeStore.create(tmp_path / "datasets" / "demo").close()
    assert not needs_demo_dataset(tmp_path)


def test_demo_serves_at_once_and_fills_its_dataset_in_the_background(tmp_path: Path) -> None:
    data = tmp_path / "data"
    proc = subprocess.Popen(
        [sys.executable, "-c", "from unit_collect.app.cli import main; main()", "demo", "--data", str(data),
         "--port", "0", "--sim-render-size", "60x80"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        url = None
        deadline = time.monotonic() + 120
        lines = []
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            match = URL_LINE.search(line)
            url = match.group(1) if match else None
        assert url, "".join(lines)
        import urllib.request

        health = None
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(url + "api/health", timeout=5) as r:
                    health = json.loads(r.read())
                break
            except OSError:
                time.sleep(0.3)
        assert health is not None
        # The page answers while the demo dataset is still being rendered, and says how far it is.
        assert not (data / "datasets" / "demo").exists()
        assert [t["title"] for t in health["tasks"]] == ["Writing the demo dataset"]
        assert (data / "datasets" / ".demo-partial").exists() or health["tasks"][0]["done"] == 0
        with urllib.request.urlopen(url + "api/datasets", timeout=5) as r:
            assert ".demo-partial" not in r.read().decode()  # a half-written store is never listed
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_repeated_warnings_are_held_back_and_counted(caplog) -> None:
    now = [0.0]
    logger = logging.getLogger("test.repeats")
    limit = RepeatLimit(60.0, clock=lambda: now[0])
    logger.addFilter(limit)
    try:
        with caplog.at_level(logging.WARNING, logger="test.repeats"):
            for k in range(67):
                now[0] = k * 0.5
                logger.warning("clock jump: offset rose by %.3f s", 0.6)
            now[0] = 100.0
            logger.warning("clock jump: offset rose by %.3f s", 0.7)
    finally:
        logger.removeFilter(limit)
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2
    assert messages[1] == "clock jump: offset rose by 0.700 s (66 more like it in the last 60 s not shown)"


def test_episode_exports_csv_and_mp4(client: TestClient) -> None:
    ep = "/api/datasets/ds/episodes/5"
    client.patch(ep, json={"invalid_spans": [[3, 5]]})
    text = client.get(f"{ep}/export.csv")
    assert text.status_code == 200 and text.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(text.text)))
    assert len(rows) == 12 and rows[0]["frame"] == "0" and float(rows[-1]["x_mm"]) == 2.0
    assert [r["invalid_span"] for r in rows[2:6]] == ["0", "1", "1", "0"]
    assert "attachment" in text.headers["content-disposition"]
    video = client.get(f"{ep}/export.mp4")
    assert video.status_code == 200 and video.headers["content-type"] == "video/mp4"
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"export-test-{os.getpid()}.mp4"
    path.write_bytes(video.content)
    try:
        capture = cv2.VideoCapture(str(path))
        frames = []
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(frame)
        capture.release()
    finally:
        path.unlink()
    assert len(frames) == 12 and frames[0].shape == (480, 640, 3)
    assert video.headers["x-video-codec"] in ("VP9", "MPEG-4 Part 2")
    assert np.asarray(frames[0][:20]).mean() < np.asarray(frames[0][200:]).mean() + 80  # the text band
