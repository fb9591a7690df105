"""Two parts of `unit-collect bench dashboard` about the first impression:

1. **The 3D view's browser CPU.** Chromium (headless, software WebGL: no GPU, as on most lab laptops'
   headless runs) on the Collect page of a real `unit-collect serve` with the simulated rig, whose object
   moves all the time. The CPU time of all of Chromium's processes (browser, renderer, GPU, utility: the
   descendants of the browser process, read from /proc) over a fixed interval, as a share of one core, for
   the 3D view shown on screen, scrolled off screen, and removed (Hide 3D view); each with rendering on
   demand (the dashboard's default) and with viser's own every-frame rendering (``viewer.render =
   always``: the code before), alternated in the same run against the same server.
2. **`make demo` to a usable page.** `unit-collect demo` (what `make demo` runs once installed) on an
   empty data directory: seconds until it prints its URL, until the API answers, until Chromium shows the
   Collect page ready, until the first live frame is drawn, and until the demo dataset is complete.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from unit_collect.app.service.launch import URL_LINE, ServerProcess, launch_chromium

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> tuple[int, float] | None:
    """(parent pid, user+system CPU seconds) of a process, from /proc/PID/stat."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def tree_cpu_s(root: int) -> float:
    """CPU seconds used so far by ``root`` and every process below it."""
    pids = [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]
    stats = {pid: s for pid in pids if (s := _stat(pid)) is not None}
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in stats.items():
        children.setdefault(ppid, []).append(pid)
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        if pid in stats:
            total += stats[pid][1]
        todo += children.get(pid, [])
    return total


def chromium_pid(profile: str) -> int:
    """The Chromium browser process started on ``profile`` (its command line names the profile)."""
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            cmdline = (p / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(arg == f"--user-data-dir={profile}".encode() for arg in cmdline) and not any(
            arg.startswith(b"--type=") for arg in cmdline
        ):
            return int(p.name)
    raise RuntimeError(f"no Chromium browser process on profile {profile}")


class ViewerCpu(BaseModel):
    """Chromium's CPU, % of one core, by how the 3D view is shown and rendered."""

    seconds_each: float
    on_demand: dict[str, float] = Field(description="shown / off_screen / removed -> % of a core.")
    every_frame: dict[str, float] = Field(description="The same with viser's own rendering (before).")
    frames_drawn_per_s: dict[str, float] = Field(description="3D frames drawn a second while shown.")


def measure_viewer_cpu(server: ServerProcess, seconds: float = 10.0) -> ViewerCpu:
    """See the module docstring (1.)."""
    from playwright.sync_api import sync_playwright

    results: dict[str, dict[str, float]] = {"demand": {}, "always": {}}
    fps: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench-viewer-") as profile, sync_playwright() as pw:
        context = launch_chromium(pw, profile, viewport={"width": 1400, "height": 1000})
        browser = chromium_pid(profile)
        page = context.new_page()
        page.goto(server.url)
        for mode in ("always", "demand", "always", "demand"):  # alternated: the machine's load moves
            setup = (
                f"localStorage.setItem('viewer.render', '{mode}'); localStorage.removeItem('viewer.hidden')"
            )
            page.evaluate(setup)
            page.goto(f"{server.base}/#collect")
            page.reload()
            page.wait_for_selector("body[data-ready=collect]", timeout=60_000)
            viewer = _viewer_frame(page)
            viewer.wait_for_function("window.unitViewer && window.unitViewer.messages >= 1", timeout=60_000)
            time.sleep(3.0)  # viser's start-up is not what is measured
            frames0 = viewer.evaluate("window.unitViewer.frames")
            results[mode].setdefault("shown", 0.0)
            results[mode]["shown"] += _cpu_percent(browser, seconds) / 2
            drawn = viewer.evaluate("window.unitViewer.frames") - frames0
            fps[mode] = fps.get(mode, 0.0) + drawn / seconds / 2
            page.evaluate("document.body.style.paddingTop = '4000px'; window.scrollTo(0, 0)")
            time.sleep(1.0)
            off = _cpu_percent(browser, seconds)
            results[mode]["off_screen"] = results[mode].get("off_screen", 0.0) + off / 2
            page.evaluate("document.body.style.paddingTop = ''")
            page.click("#viewer-toggle-live")  # Hide 3D view: the iframe is removed
            time.sleep(1.0)
            removed = _cpu_percent(browser, seconds)
            results[mode]["removed"] = results[mode].get("removed", 0.0) + removed / 2
        context.close()
    if fps.get("always", 0) == 0:  # viser's own loop does not count frames: it draws each animation frame
        fps.pop("always", None)
    return ViewerCpu(
        seconds_each=seconds,
        on_demand=results["demand"],
        every_frame=results["always"],
        frames_drawn_per_s=fps,
    )


def _viewer_frame(page: Any) -> Any:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        for frame in page.frames:
            if frame.parent_frame is not None and "/viewer/" in frame.url:
                return frame
        time.sleep(0.2)
    raise RuntimeError("the 3D view's frame did not appear")


def _cpu_percent(pid: int, seconds: float) -> float:
    start_cpu, start = tree_cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return 100.0 * (tree_cpu_s(pid) - start_cpu) / (time.monotonic() - start)


class DemoStart(BaseModel):
    """Seconds from starting `unit-collect demo` on an empty data directory."""

    url_printed_s: float
    api_answers_s: float
    page_usable_s: float = Field(description="Chromium shows the Collect page ready (data-ready).")
    first_live_frame_s: float | None = Field(description="The page drew its first live tactile frame.")
    demo_dataset_done_s: float | None = Field(description="The demo dataset complete (null: not in time).")


def measure_demo_start(timeout_s: float = 300.0) -> DemoStart:
    """See the module docstring (2.)."""
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="bench-demo-") as tmp:
        data = Path(tmp) / "data"
        t0 = time.monotonic()
        argv = [sys.executable, "-c", "from unit_collect.app.cli import main; main()", "demo"]
        proc = subprocess.Popen(
            [*argv, "--data", str(data), "--port", "0"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        try:
            url = None
            while url is None:
                line = proc.stdout.readline() if proc.stdout else ""
                if not line and proc.poll() is not None:
                    raise RuntimeError("unit-collect demo exited before printing its URL")
                match = URL_LINE.search(line)
                url = match.group(1) if match else None
            printed = time.monotonic() - t0
            while True:
                try:
                    with urllib.request.urlopen(url + "api/health", timeout=5):
                        break
                except OSError:
                    time.sleep(0.1)
            answers = time.monotonic() - t0
            with (
                tempfile.TemporaryDirectory(prefix="bench-demo-chromium-") as profile,
                sync_playwright() as pw,
            ):
                context = launch_chromium(pw, profile)
                page = context.new_page()
                page.goto(url + "#collect")
                page.wait_for_selector("body[data-ready=collect]", timeout=int(timeout_s * 1000))
                usable = time.monotonic() - t0
                try:
                    live = "window.unitLive && window.unitLive.frames >= 1"
                    page.wait_for_function(live, timeout=int(timeout_s * 1000))
                    first_frame: float | None = time.monotonic() - t0
                except Exception:
                    first_frame = None
                context.close()
            done = None
            deadline = t0 + timeout_s
            while time.monotonic() < deadline:
                if (data / "datasets" / "demo").is_dir():
                    done = time.monotonic() - t0
                    break
                time.sleep(0.5)
        finally:
            os.killpg(proc.pid, 2)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, 9)
                proc.wait()
    return DemoStart(
        url_printed_s=printed,
        api_answers_s=answers,
        page_usable_s=usable,
        first_live_frame_s=first_frame,
        demo_dataset_done_s=done,
    )
