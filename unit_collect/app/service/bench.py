"""`unit-collect bench dashboard`: live-view latency in a real browser, and API latency under load.

1. **Capture to browser.** A real `unit-collect serve` (simulated Mini + simulated Motive) and Debian's
   Chromium (Playwright, headless) on the Collect page. For each live frame the page computes
   ``performance.timeOrigin + performance.now()`` once the JPEG is decoded and drawn, minus the frame's
   capture timestamp from its header (same host clock). Reported: p50/p95/max and the frames per second
   the page received.
   The same for a Python client over the WebSocket and over ``GET /api/live.mjpeg`` (WS vs MJPEG).
2. **API under load.** While an episode records and a tiny pretraining job trains, ``n_viewers``
   WebSocket clients take and decode every live frame as a browser would, and a client polls the API
   (health, recording, episodes, jobs). Reported: API p50/p99 and the recording's dropped frames.
3. **The 3D view's browser CPU** (shown, off screen, removed; on demand vs every frame) and **`make demo`
   to a usable page**: :mod:`unit_collect.app.service.bench_viewer`.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import re
import statistics
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, Field

from unit_collect.app.service.bench_viewer import DemoStart, ViewerCpu, measure_demo_start, measure_viewer_cpu
from unit_collect.app.service.hub import unpack_frame
from unit_collect.app.service.launch import ServerProcess, launch_chromium, start_server, wait_for_viewer
from unit_collect.core.conventions import POSE_VALID_KEY, TIMESTAMP_KEY

logger = logging.getLogger(__name__)

API_PATHS = ("/api/health", "/api/recording", "/api/datasets/bench-train/episodes", "/api/jobs")


class DashboardBench(BaseModel):
    """Figures of one run (milliseconds unless named otherwise)."""

    server_args: list[str]
    live_frames: int = Field(description="Frames the browser decoded during the latency measurement.")
    live_fps: float
    latency_p50_ms: float | None
    latency_p95_ms: float | None
    latency_max_ms: float | None
    ws_client_p50_ms: float | None = Field(
        None, description="Python client: capture -> received + decoded (WS)."
    )
    ws_client_p95_ms: float | None = None
    mjpeg_client_p50_ms: float | None = Field(None, description="Same client over GET /api/live.mjpeg.")
    mjpeg_client_p95_ms: float | None = None
    viewers: int
    viewer_fps: list[float] = Field(description="Frames per second each WebSocket viewer decoded.")
    api_requests: int
    api_p50_ms: float | None
    api_p99_ms: float | None
    api_max_ms: float | None
    recorded_frames: int
    expected_frames: int = Field(description="Episode duration x rate: what a perfect recorder writes.")
    dropped_frames: int = Field(description="Recorder ticks without a new frame during the episode.")
    job_state: str
    viewer_cpu: ViewerCpu | None = None
    demo_start: DemoStart | None = None
    notes: list[str] = Field(default_factory=list)

    def report(self) -> str:
        def ms(v: float | None) -> str:
            return "n/a" if v is None else f"{v:.1f} ms"

        lines = [
            f"server: unit-collect serve {' '.join(self.server_args)}",
            f"live view (Chromium): {self.live_frames} frames at {self.live_fps:.1f} fps; capture->decoded "
            f"p50 {ms(self.latency_p50_ms)}, p95 {ms(self.latency_p95_ms)}, max {ms(self.latency_max_ms)}",
            f"WebSocket vs MJPEG (Python client, capture->decoded): WS p50 {ms(self.ws_client_p50_ms)} "
            f"p95 {ms(self.ws_client_p95_ms)}; MJPEG p50 {ms(self.mjpeg_client_p50_ms)} "
            f"p95 {ms(self.mjpeg_client_p95_ms)}",
            f"under load ({self.viewers} viewers at {', '.join(f'{f:.1f}' for f in self.viewer_fps)} fps, "
            f"recording, pretraining job {self.job_state}): API {self.api_requests} requests, "
            f"p50 {ms(self.api_p50_ms)}, p99 {ms(self.api_p99_ms)}, max {ms(self.api_max_ms)}",
            f"recording: {self.recorded_frames} frames of {self.expected_frames} expected, "
            f"{self.dropped_frames} dropped ticks",
        ]
        if self.viewer_cpu is not None:
            v = self.viewer_cpu
            for label, figures in (("on demand", v.on_demand), ("every frame (before)", v.every_frame)):
                lines.append(
                    f"3D view, Chromium CPU ({label}, % of one core over {v.seconds_each:g} s): shown "
                    f"{figures.get('shown', 0):.0f} %, off screen {figures.get('off_screen', 0):.0f} %, "
                    f"removed (Hide 3D view) {figures.get('removed', 0):.0f} %"
                )
            if v.frames_drawn_per_s:
                lines.append(
                    f"3D frames drawn while shown (on demand): {v.frames_drawn_per_s.get('demand', 0):.1f}/s"
                )
        if self.demo_start is not None:
            d = self.demo_start
            lines.append(
                f"unit-collect demo on an empty data dir: URL after {d.url_printed_s:.1f} s, API "
                f"{d.api_answers_s:.1f} s, page usable {d.page_usable_s:.1f} s, first live frame "
                f"{_s(d.first_live_frame_s)}, demo dataset complete {_s(d.demo_dataset_done_s)}"
            )
        lines += self.notes
        return "\n".join(lines)


def _s(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f} s"


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def measure_browser_latency(server: ServerProcess, duration_s: float) -> tuple[list[float], float]:
    """Latencies (ms) of the frames Chromium decoded on the Collect page, and its frame rate."""
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="bench-chromium-") as profile, sync_playwright() as pw:
        context = launch_chromium(pw, profile)
        page = context.new_page()
        page.goto(server.url)
        page.wait_for_function("window.unitLive && window.unitLive.frames >= 3", timeout=60_000)
        page.evaluate("window.unitLive.latencies_ms = []; window.unitLive.frames = 0")
        t0 = time.monotonic()
        time.sleep(duration_s)
        latencies = page.evaluate("window.unitLive.latencies_ms")
        fps = page.evaluate("window.unitLive.frames") / (time.monotonic() - t0)
        context.close()
    return [float(v) for v in latencies], fps


def measure_ws_client(server: ServerProcess, duration_s: float) -> list[float]:
    """Capture -> received and decoded (ms) for a Python WebSocket client of /ws/live."""
    from websockets.sync.client import connect

    out: list[float] = []
    deadline = time.monotonic() + duration_s
    with connect(server.base.replace("http://", "ws://") + "/ws/live", max_size=2**22) as ws:
        while time.monotonic() < deadline:
            message = ws.recv(timeout=5)
            if isinstance(message, bytes):
                header, jpeg = unpack_frame(message)
                cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                out.append(1e3 * (time.time() - header["t"]))
    return out


def measure_mjpeg_client(server: ServerProcess, duration_s: float) -> list[float]:
    """Capture -> received and decoded (ms) for a client of GET /api/live.mjpeg."""
    out: list[float] = []
    deadline = time.monotonic() + duration_s
    with urllib.request.urlopen(server.base + "/api/live.mjpeg", timeout=10) as stream:
        while time.monotonic() < deadline:
            headers: dict[str, str] = {}
            line = stream.readline()
            while line.strip() != b"":  # the boundary line, then the part headers up to a blank line
                key, _, value = line.decode().partition(":")
                headers[key.strip().lower()] = value.strip()
                line = stream.readline()
            if "content-length" not in headers:
                continue
            jpeg = stream.read(int(headers["content-length"]))
            stream.readline()
            cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            out.append(1e3 * (time.time() - float(headers["x-capture-time"])))
    return out


async def _viewer(url: str, stop: asyncio.Event, counts: list[int], k: int) -> None:
    import websockets

    async with websockets.connect(url, max_size=2**22) as ws:
        while not stop.is_set():
            try:
                message = await asyncio.wait_for(ws.recv(), timeout=0.5)
            except asyncio.TimeoutError:
                continue
            if isinstance(message, bytes):
                _, jpeg = unpack_frame(message)
                await asyncio.to_thread(cv2.imdecode, np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                counts[k] += 1


def _run_viewers(url: str, n: int, stop_flag: threading.Event, counts: list[int]) -> None:
    async def main() -> None:
        stop = asyncio.Event()
        tasks = [asyncio.create_task(_viewer(url, stop, counts, k)) for k in range(n)]
        while not stop_flag.is_set():
            await asyncio.sleep(0.1)
        stop.set()
        await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(main())


def _poll_api(server: ServerProcess, stop: threading.Event, out: list[float], period_s: float = 0.05) -> None:
    k = 0
    while not stop.is_set():
        path = API_PATHS[k % len(API_PATHS)]
        k += 1
        t0 = time.perf_counter()
        try:
            with urllib.request.urlopen(server.base + path, timeout=10) as response:
                response.read()
        except OSError as exc:
            logger.warning("API request %s failed: %s", path, exc)
            continue
        out.append(1e3 * (time.perf_counter() - t0))
        time.sleep(period_s)


def measure_under_load(server: ServerProcess, duration_s: float, n_viewers: int) -> dict:
    """API latencies and recording health while recording, training and serving ``n_viewers``."""
    # A short episode to train on, then the episode that records during the measurement.
    for name in ("bench-train", "bench"):  # selecting never creates a dataset: that is its own request
        server.post_json("/api/datasets", {"name": name})
    server.post_json("/api/recording/select", {"dataset": "bench-train", "object": "ball"})
    server.post_json("/api/recording/start", {"countdown_s": 0, "duration_s": 3.0})
    deadline = time.monotonic() + 60
    while server.get_json("/api/recording")["health"]["state"] != "idle" and time.monotonic() < deadline:
        time.sleep(0.2)
    job = server.post_json(
        "/api/jobs",
        {"kind": "pretrain", "dataset": "bench-train", "preset": "tiny", "name": "bench",
         "config": {"trainer": {"steps": 1000, "batch_size": 4}}},
    )  # fmt: skip
    while server.get_json(f"/api/jobs/{job['id']}")["state"] == "queued" and time.monotonic() < deadline:
        time.sleep(0.2)
    server.post_json("/api/recording/select", {"dataset": "bench", "object": "ball"})
    stop = threading.Event()
    counts = [0] * n_viewers
    latencies: list[float] = []
    ws_url = server.base.replace("http://", "ws://") + "/ws/live"
    threads = [
        threading.Thread(target=_run_viewers, args=(ws_url, n_viewers, stop, counts), daemon=True),
        threading.Thread(target=_poll_api, args=(server, stop, latencies), daemon=True),
    ]
    server.post_json("/api/recording/start", {"countdown_s": 0})
    t0 = time.monotonic()
    for t in threads:
        t.start()
    time.sleep(duration_s)
    status = server.get_json("/api/recording")["health"]
    stop.set()
    for t in threads:
        t.join(timeout=10)
    elapsed = time.monotonic() - t0
    result = server.post_json("/api/recording/stop")["last_result"] or {}
    job_state = server.get_json(f"/api/jobs/{job['id']}")["state"]
    if job_state in ("queued", "running"):
        server.post_json(f"/api/jobs/{job['id']}/cancel")
    return {
        "latencies": latencies,
        "viewer_fps": [c / elapsed for c in counts],
        "recorded": int(result.get("frames", 0)),
        "expected": round(float(result.get("duration_s", 0.0)) * status["rate_hz"]),
        "dropped": int(status["dropped_frames"]),
        "job_state": job_state,
    }


def run_dashboard_bench(
    *,
    duration_s: float = 10.0,
    n_viewers: int = 5,
    server_args: list[str] | None = None,
    viewer_cpu: bool = True,
    demo: bool = True,
) -> DashboardBench:
    """The latency and load measurements against one fresh server on a temporary data directory; then
    (``viewer_cpu``) the 3D view's CPU against a server with the viewer, and (``demo``) the demo's start."""
    cpu = start = None
    if viewer_cpu:
        with (
            tempfile.TemporaryDirectory(prefix="bench-viewer-data-") as data,
            start_server(
                Path(data), args=["--sensor", "sim", "--mocap", "sim", "--sim-render-size", "60x80"]
            ) as srv,
        ):
            cpu = measure_viewer_cpu(srv, seconds=duration_s)
    if demo:
        start = measure_demo_start()
    args = server_args or ["--sensor", "sim", "--mocap", "sim", "--no-viewer"]
    with (
        tempfile.TemporaryDirectory(prefix="bench-dashboard-") as data,
        start_server(Path(data), args=args) as srv,
    ):
        latencies, fps = measure_browser_latency(srv, duration_s)
        ws_client = measure_ws_client(srv, duration_s / 2)
        mjpeg_client = measure_mjpeg_client(srv, duration_s / 2)
        load = measure_under_load(srv, duration_s, n_viewers)
    api = load["latencies"]
    notes = []
    if latencies and statistics.median(latencies) > 1000:
        notes.append("note: latencies above a second mean the simulated Mini renders late (busy CPU)")
    return DashboardBench(
        server_args=args,
        live_frames=len(latencies),
        live_fps=fps,
        latency_p50_ms=_pct(latencies, 50),
        latency_p95_ms=_pct(latencies, 95),
        latency_max_ms=max(latencies) if latencies else None,
        ws_client_p50_ms=_pct(ws_client, 50),
        ws_client_p95_ms=_pct(ws_client, 95),
        mjpeg_client_p50_ms=_pct(mjpeg_client, 50),
        mjpeg_client_p95_ms=_pct(mjpeg_client, 95),
        viewers=n_viewers,
        viewer_fps=load["viewer_fps"],
        api_requests=len(api),
        api_p50_ms=_pct(api, 50),
        api_p99_ms=_pct(api, 99),
        api_max_ms=max(api) if api else None,
        recorded_frames=load["recorded"],
        expected_frames=load["expected"],
        dropped_frames=load["dropped"],
        job_state=load["job_state"],
        viewer_cpu=cpu,
        demo_start=start,
        notes=notes,
    )


class CaptureUnderLoad(BaseModel):
    """One long recording from the dashboard while Chromium shows the Collect page with the 3D view."""

    capture: str = Field(description="process: capture in a process of its own; thread: in the server.")
    load: str = Field(description="What else ran: CPU hogs, a tiny pretraining job.")
    minutes: float
    expected_frames: int = Field(description="Episode duration x rate: every tick writes a frame or a loss.")
    recorded_frames: int
    frames_lost: dict[str, int] = Field(description="Lost frames by cause: sensor, recorder, disk.")
    late_ticks: int
    pose_valid_fraction: float | None
    invalid_runs: list[tuple[float, float]] = Field(
        default_factory=list,
        description="The longest runs of frames without a valid pose: (start s into the episode, length s).",
    )
    tags: list[str]
    server_warnings: dict[str, int] = Field(
        default_factory=dict,
        description="WARNING lines in the server's last 200 lines of output, numbers blanked, counted.",
    )
    render_size: list[int] | None = Field(None, description="The simulated Mini's taxim resolution at start.")
    browser_fps: float = Field(description="Live frames the Collect page decoded per second meanwhile.")
    viewer_connected: bool = Field(description="The 3D view's canvas and WebSocket were up on the page.")
    job_state: str | None

    def report(self) -> str:
        lost = self.frames_lost
        total = sum(lost.values())
        valid = "n/a" if self.pose_valid_fraction is None else f"{100 * self.pose_valid_fraction:.1f}%"
        return (
            f"dashboard recording ({self.capture} capture, {self.load}, Chromium on Collect with the 3D view "
            f"{'connected' if self.viewer_connected else 'NOT connected'}): {self.recorded_frames} of "
            f"{self.expected_frames} frames in {self.minutes:g} min, lost {total} (sensor {lost['sensor']}, "
            f"recorder {lost['recorder']}, disk {lost['disk']}), late ticks {self.late_ticks}, pose valid "
            f"{valid} (longest invalid runs {self.invalid_runs or 'none'}), render {self.render_size}, "
            f"live view {self.browser_fps:.1f} fps in the browser, job "
            f"{self.job_state}, tags {self.tags or 'none'}, server warnings {self.server_warnings or 'none'}"
        )


def _viser_connected(page: Any) -> bool:
    """Whether the Collect page's 3D view connected (:func:`wait_for_viewer`); a failure is logged."""
    try:
        wait_for_viewer(page)
    except Exception as exc:  # playwright's TimeoutError: report it, measure on
        logger.warning("the 3D view did not connect: %s", exc)
        return False
    return True


def invalid_runs(valid: np.ndarray, t: np.ndarray, most: int = 3) -> list[tuple[float, float]]:
    """The ``most`` longest runs of ``valid == False``: (start s after ``t[0]``, length s), longest first."""
    bad = np.concatenate([[False], ~np.asarray(valid, bool), [False]])
    edges = np.flatnonzero(np.diff(bad.astype(np.int8)))
    starts, stops = edges[::2], edges[1::2]  # run i covers frames starts[i] .. stops[i] - 1
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    runs = [(float(t[a] - t[0]), float(t[b - 1] - t[a]) + period) for a, b in zip(starts, stops, strict=True)]
    return [(round(s, 1), round(n, 1)) for s, n in sorted(runs, key=lambda r: -r[1])[:most]]


def run_capture_under_load(
    *,
    minutes: float = 5.0,
    capture: str = "process",
    hogs: int = 0,
    train: bool = True,
    server_args: list[str] | None = None,
) -> CaptureUnderLoad:
    """Record ``minutes`` from a fresh ``unit-collect serve`` (simulated rig, 3D view on) with Chromium on
    the Collect page, ``hogs`` CPU hogs and (``train``) a tiny pretraining job running, the sensor
    capturing per ``capture``; the frames lost by cause come from the committed episode's metadata.

    The job is launched from the dashboard (``POST /api/jobs``), so it runs as a user's job would: under
    the local executor, at its priority (docs/training.md)."""
    from playwright.sync_api import sync_playwright

    from unit_collect.app.recorder.bench import CLI, BackgroundLoad
    from unit_collect.core.store import EpisodeStore

    args = server_args or ["--sensor", "sim", "--mocap", "sim"]
    duration_s = minutes * 60.0
    with (
        tempfile.TemporaryDirectory(prefix="bench-capture-load-") as data,
        BackgroundLoad(hogs=hogs) as load,
    ):
        if train:  # the job's dataset, there before the server starts
            dataset = [str(Path(data) / "datasets" / "bench-train"), "--objects", "ball,usb_plug"]
            subprocess.run([*CLI, "sim-dataset", *dataset, "--episodes", "2", "--frames", "8"], check=True)
        env = {"UNIT_COLLECT_CAPTURE": capture}
        with (
            start_server(Path(data), args=args, env=env, timeout_s=600) as srv,
            tempfile.TemporaryDirectory(prefix="bench-chromium-") as profile,
            sync_playwright() as pw,
        ):
            job = None
            if train:
                body = {"kind": "pretrain", "dataset": "bench-train", "preset": "tiny", "name": "load"}
                body["config"] = {"trainer": {"steps": 1_000_000, "batch_size": 4}}
                job = srv.post_json("/api/jobs", body)["id"]
            context = launch_chromium(pw, profile, viewport={"width": 1400, "height": 1000})
            page = context.new_page()
            page.goto(f"{srv.url}#collect" if "?" in srv.url else f"{srv.base}/#collect")
            page.wait_for_selector("body[data-ready=collect]", timeout=60_000)
            connected = _viser_connected(page)
            srv.post_json("/api/datasets", {"name": "bench-load"})  # select never creates one
            srv.post_json("/api/recording/select", {"dataset": "bench-load", "object": "ball"})
            page.evaluate("window.unitLive.frames = 0")
            t0 = time.monotonic()
            srv.post_json("/api/recording/start", {"countdown_s": 0, "duration_s": duration_s})
            deadline = t0 + duration_s + 120
            while srv.get_json("/api/recording")["health"]["state"] != "idle" and time.monotonic() < deadline:
                time.sleep(1.0)
            fps = page.evaluate("window.unitLive.frames") / (time.monotonic() - t0)
            status = srv.get_json("/api/recording")
            job_state = None if job is None else srv.get_json(f"/api/jobs/{job}")["state"]
            warnings = collections.Counter(
                re.sub(r"\d+(\.\d+)?", "N", line.split(" WARNING ", 1)[1].strip())
                for line in list(srv.output)
                if " WARNING " in line
            )
            context.close()
        result = status.get("last_result") or {}
        store = EpisodeStore.open(Path(data) / "datasets" / "bench-load", mode="r")
        if result.get("index") is None or store.n_episodes == 0:
            raise RuntimeError(f"the dashboard recording committed no episode: {result.get('reason')}")
        meta = store.episode_meta(int(result["index"]))
        stats = meta.extra["recording"]
        episode = store.episode(int(result["index"]), keys=[POSE_VALID_KEY, TIMESTAMP_KEY])
        runs = invalid_runs(episode[POSE_VALID_KEY], episode[TIMESTAMP_KEY])
        store.close()
    what = [load.describe()] if hogs else []
    what += ["tiny pretraining job from the dashboard"] if train else []
    return CaptureUnderLoad(
        capture=capture,
        load=" + ".join(what) or "no added load",
        minutes=minutes,
        expected_frames=round(duration_s * float(status["health"]["rate_hz"])),
        recorded_frames=int(stats["frames"]),
        frames_lost=stats["frames_lost"],
        late_ticks=int(stats["late_ticks"]),
        pose_valid_fraction=stats["pose_valid_fraction"],
        invalid_runs=runs,
        tags=list(meta.tags),
        server_warnings=dict(warnings),
        render_size=meta.camera.get("render_size"),
        browser_fps=fps,
        viewer_connected=connected,
        job_state=job_state,
    )
