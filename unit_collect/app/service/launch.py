"""Start `unit-collect serve` as a real subprocess and wait until it answers, and Debian's Chromium through
Playwright (benchmarks, browser tests)."""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections import deque
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

URL_LINE = re.compile(r"UniT Collect dashboard: (http://\S+)")


class ServerStartError(RuntimeError):
    """The server exited or did not answer in time; the message carries its last output lines."""


class ServerProcess:
    """A running ``unit-collect serve``; ``url`` is its base URL (with the token query, if any)."""

    def __init__(self, proc: subprocess.Popen, url: str, output: deque[str]) -> None:
        self.proc = proc
        self.url = url
        self.output = output

    @property
    def base(self) -> str:
        """Scheme, host and port, without path or query."""
        return self.url.split("/?")[0].rstrip("/")

    @property
    def token(self) -> str | None:
        match = re.search(r"[?&]token=([^&]+)", self.url)
        return match.group(1) if match else None

    def request(self, method: str, path: str, body: object | None = None, timeout_s: float = 30.0) -> object:
        """JSON request (with the token when the server has one); raises urllib's HTTPError on 4xx/5xx."""
        data = json.dumps(body).encode() if body is not None else None
        request = urllib.request.Request(self.base + path, data=data, method=method)
        if body is not None:
            request.add_header("Content-Type", "application/json")
        if self.token:
            request.add_header("Authorization", f"Bearer {self.token}")
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            return json.loads(response.read())

    def get_json(self, path: str, timeout_s: float = 10.0) -> object:
        return self.request("GET", path, timeout_s=timeout_s)

    def post_json(self, path: str, body: object | None = None, timeout_s: float = 30.0) -> object:
        return self.request("POST", path, body, timeout_s=timeout_s)

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGINT (uvicorn's graceful shutdown: the episode in progress is committed), then SIGKILL."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_server(
    data_dir: Path,
    *,
    args: list[str] | None = None,
    timeout_s: float = 120.0,
    wait_for_frames: bool = True,
    env: dict[str, str] | None = None,
) -> ServerProcess:
    """Run ``unit-collect serve --data DATA_DIR --port 0 ARGS`` and wait for /api/health (and live frames).

    Waits until the devices and the 3D viewer are up (health ``starting`` false: the server answers
    before that); ``wait_for_frames`` also waits until the recorder measures a frame rate, i.e. the sensor
    delivers.
    """
    argv = [
        sys.executable,
        "-c",
        "from unit_collect.app.cli import main; main()",
        "serve",
        "--data",
        str(data_dir),
    ]
    argv += ["--port", "0", *(args or [])]
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
    )
    output: deque[str] = deque(maxlen=200)
    found = threading.Event()
    url: list[str] = []

    def pump() -> None:
        for line in proc.stdout or ():
            output.append(line.rstrip())
            match = URL_LINE.search(line)
            if match and not url:
                url.append(match.group(1))
                found.set()

    threading.Thread(target=pump, name="serve-output", daemon=True).start()
    deadline = time.monotonic() + timeout_s

    def fail(why: str) -> ServerStartError:
        proc.kill()
        return ServerStartError(f"{why}; last output:\n" + "\n".join(output))

    while not found.wait(0.2):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise fail("the server did not print its URL")
    server = ServerProcess(proc, url[0], output)
    while True:
        if proc.poll() is not None or time.monotonic() > deadline:
            raise fail("the server did not become ready")
        try:
            health = server.get_json("/api/health", timeout_s=5)
        except OSError:
            time.sleep(0.3)
            continue
        recording = health.get("recording") if isinstance(health, dict) else None
        rate = ((recording or {}).get("health") or {}).get("measured_rate_hz", 0.0)
        started = isinstance(health, dict) and not health.get("starting", False)
        if started and (not wait_for_frames or rate > 0):
            return server
        time.sleep(0.3)


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]


def launch_chromium(pw: Any, profile: str | Path, **options: Any) -> Any:
    """Debian's Chromium, headless, on a fresh ``profile`` directory, with no network services of its own.

    ``pw`` is a started ``sync_playwright()``; ``options`` go to ``launch_persistent_context`` (e.g.
    ``viewport``). Used by this benchmark and by the browser tests, so both drive the same browser.
    """
    return pw.chromium.launch_persistent_context(
        str(profile), executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS, **options
    )


def wait_for_viewer(page: Any, iframe: str = "#viewer-live", timeout_ms: int = 60_000) -> None:
    """Wait until the 3D view in ``iframe`` of a Playwright ``page`` drew its canvas and viser's server
    reached its client: messages over the /viewer relay, counted by viewer-frame.js (which the relay
    loads first; viser's own panel is hidden on the page). Raises Playwright's TimeoutError otherwise."""
    page.frame_locator(iframe).locator("canvas").first.wait_for(timeout=timeout_ms)
    viewer = next(f for f in page.frames if f.url.split("?")[0].endswith("/viewer/") and f.parent_frame)
    viewer.wait_for_function("window.unitViewer && window.unitViewer.messages >= 1", timeout=timeout_ms)
