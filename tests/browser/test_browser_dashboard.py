"""End to end through the UI in Chromium, against a real `unit-collect serve` with the simulated Mini and
the simulated Motive: record episodes on the Collect page, find them in Episodes, label (text shown
escaped) and trim one, freeze a split, launch a tiny pretraining job and watch it finish. Saves the
screenshots used in docs/dashboard.md."""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

from unit_collect.app.service.launch import wait_for_viewer

DOCS_IMG = Path(__file__).resolve().parents[2] / "docs" / "img"
#: `make screenshots` sets this to docs/img to refresh the docs' images; tests write to a temp folder.
REFRESH = os.environ.get("UNIT_COLLECT_SCREENSHOTS")
SCREENSHOTS = Path(REFRESH) if REFRESH else Path(tempfile.mkdtemp(prefix="dashboard-screenshots-"))
pytestmark = [pytest.mark.browser, pytest.mark.slow]

HOSTILE_LABEL = '<img src=x onerror="window.pwned=1">nut'


def api(server, path: str) -> object:
    with urllib.request.urlopen(server.base + path, timeout=10) as response:
        return json.loads(response.read())


def shot(page, name: str) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / f"dashboard-{name}.png"))


def wait_until(condition, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.2)


def open_page(page, server, name: str) -> None:
    page.goto(f"{server.base}/#{name}")
    page.wait_for_selector(f"body[data-ready={name}]", timeout=90_000)


def test_record_label_trim_split_and_train_through_the_ui(page, server) -> None:
    dialogs: list[str] = []

    def on_dialog(dialog) -> None:
        dialogs.append(dialog.type)
        dialog.accept("e2e" if dialog.type == "prompt" else None)

    page.on("dialog", on_dialog)
    started = time.time()

    # --- Collect: a new dataset, the live view, one episode with Record/Stop, one with a duration ---
    open_page(page, server, "collect")
    # A store left directly in the data directory is not listed, and the page says where it must go.
    hint = page.wait_for_selector("#hints:not([hidden]) li", timeout=60_000).inner_text()
    assert "/misplaced looks like a dataset but is not listed" in hint and "/datasets/NAME/" in hint
    page.click("#hints-close")
    page.wait_for_function("window.unitLive.frames >= 2", timeout=90_000)
    page.keyboard.press("?")  # the help dialog: Esc closes it (it is not Stop while it is open)
    page.wait_for_selector("#help[open]")
    page.keyboard.press("Escape")
    page.wait_for_function("!document.getElementById('help').open")
    # A dataset this rig cannot record into: said on the page before Record is pressed.
    page.select_option("#page-collect select[name=dataset]", "images_only")
    page.wait_for_selector("#dataset-problem:not([hidden]):has-text('other keys')")
    assert page.is_disabled("#record")
    page.click("text=New…")
    page.wait_for_function("document.querySelector('select[name=dataset]').value === 'e2e'")
    page.fill("input[name=object]", "ball")
    page.press("input[name=object]", "Tab")  # change event: select the object
    page.fill("input[name=countdown]", "3")  # long enough for a starved page to show it
    page.click("#record")
    page.wait_for_selector(".countdown:not([hidden])", timeout=60_000)  # the countdown shows first
    page.wait_for_selector(".rec-dot:not([hidden])", timeout=60_000)
    page.wait_for_function(
        "document.querySelector('.rec-dot').textContent.match(/REC ([3-9]|\\d\\d)/)", timeout=20_000
    )
    assert page.get_attribute("#viewer-live", "src") == "/viewer/"  # same origin, relayed by the service
    wait_for_viewer(page, "#viewer-live", 90_000)
    shot(page, "collect")
    # Software WebGL (no GPU here) costs the test machine's CPU: hide the 3D view until the next shot.
    page.click("#viewer-toggle-live")
    page.reload()  # the recording belongs to the server: a reload shows it still running
    page.wait_for_selector("body[data-ready=collect]")
    page.wait_for_selector(".rec-dot:not([hidden])", timeout=60_000)
    page.keyboard.press("s")  # keyboard shortcut: stop
    page.wait_for_selector("text=Saved episode 0", timeout=90_000)
    page.fill("input[name=countdown]", "0")
    page.fill("input[name=duration]", "1.5")
    page.evaluate("document.activeElement.blur()")  # shortcuts are off while typing in a field
    page.keyboard.press("r")  # record again; stops by itself after 1.5 s, and says so
    page.wait_for_selector("text=Saved episode 1", timeout=90_000)
    episodes = api(server, "/api/datasets/e2e/episodes")
    assert [e["object"] for e in episodes] == ["ball", "ball"]
    assert all(e["stored_frames"] >= 3 for e in episodes)
    assert page.is_hidden("#dataset-problem")
    page.keyboard.press("x")  # Discard last: a soft delete, undone from its toast
    page.click(".toast:has-text('Discarded episode 1') button:has-text('Undo')")
    page.wait_for_selector("text=Episode 1 restored")
    assert [e["deleted"] for e in api(server, "/api/datasets/e2e/episodes")] == [False, False]

    # --- Jobs: launch a tiny pretraining run from the form (it trains while we label) ---
    open_page(page, server, "jobs")
    page.select_option("select[name=kind]", "pretrain")
    page.select_option("#page-jobs select[name=dataset]", "e2e")
    page.select_option("select[name=preset]", "tiny")
    page.click("text=Configuration (defaults of the preset)")
    assert page.input_value("#cfg-trainer-steps") == "200"  # the preset's default is shown
    page.fill("#cfg-trainer-steps", "-1")
    page.click("#launch")
    page.wait_for_selector("text=trainer.steps: must be >= 1")  # bounds enforced before sending
    page.fill("#cfg-trainer-steps", "3")
    page.fill("#cfg-trainer-batch_size", "4")
    page.fill("#cfg-trainer-log_every", "1")
    page.fill("input[name=name]", "tiny e2e run")
    page.click("#launch")
    page.wait_for_selector("#job-detail:not([hidden])")
    # A pose head chained behind the pretraining still running: it waits, and can be cancelled.
    page.select_option("select[name=kind]", "pose")
    page.select_option("select[name=representation]", index=1)
    assert "starts after it" in page.locator("select[name=representation] option").nth(1).inner_text()
    page.fill("input[name=name]", "chained head")
    page.click("#launch")
    chained = "#job-table tr:has-text('chained head')"
    page.wait_for_selector(f"{chained} .dependency.waiting:has-text('waiting for tiny e2e run')")
    page.click(f"{chained} button.cancel")
    page.wait_for_selector(f"{chained} .badge.cancelled")

    # --- Episodes: open, label with hostile text, trim with the keyboard ---
    open_page(page, server, "episodes")
    page.select_option("#page-episodes select[name=dataset]", "e2e")
    page.click("#episode-table tbody tr[data-index='0']")
    page.wait_for_function("document.getElementById('player-frame').naturalWidth === 320")
    page.fill("#labels input[name=object]", HOSTILE_LABEL)
    page.fill("#labels input[name=tags]", "e2e, pressed")
    page.fill("#labels textarea[name=notes]", "recorded by the browser test")
    page.click("#save-labels")
    page.wait_for_selector("text=Labels saved")
    cell = page.locator("#episode-table tbody tr[data-index='0'] td.object")
    assert cell.inner_text() == HOSTILE_LABEL  # shown as text ...
    assert page.evaluate("window.pwned") is None  # ... never run as HTML
    page.keyboard.press("ArrowRight")
    page.keyboard.press("[")
    page.wait_for_selector("text=kept 1–")
    stored = episodes[0]["stored_frames"]
    page.keyboard.press("Shift+ArrowRight")  # clipped to the last frame when the episode is short
    page.keyboard.press("ArrowLeft")
    page.keyboard.press("]")
    end = min(1 + 10, stored - 1) - 1
    page.wait_for_selector(f"text=kept 1–{end}")
    page.click("#viewer-toggle-episode")  # show the episode's poses in 3D for the screenshot
    wait_for_viewer(page, "#viewer-episode", 90_000)
    shot(page, "episodes")
    labelled = api(server, "/api/datasets/e2e/episodes/0")
    user_tags = [t for t in labelled["tags"] if t not in labelled["quality_tags"]]  # e.g. mocap_silent stays
    assert labelled["object"] == HOSTILE_LABEL and user_tags == ["e2e", "pressed"]
    assert labelled["trim"] == [1, end + 1]

    # --- Splits: freeze one (grouped by episode), audit it ---
    open_page(page, server, "splits")
    page.select_option("#page-splits select[name=dataset]", "e2e")
    page.fill("input[name=val_ratio]", "0.5")
    page.click("#freeze-split")
    page.wait_for_selector("#frozen-badge")
    sides = page.locator("#split-table td.side").all_inner_texts()
    assert sorted(sides) == ["train", "val"]
    page.click("#audit-split")
    page.wait_for_selector("#audit-result")
    shot(page, "splits")
    page.fill("input[name=seed]", "7")  # a different split replaces the frozen one only when confirmed
    page.click("#freeze-split")
    page.wait_for_selector("text=it replaced the split with digest")

    # --- Jobs: back on the page, watch the run finish ---
    open_page(page, server, "jobs")
    page.click("#job-table a:has-text('tiny e2e run')")
    page.wait_for_selector("#job-table .badge.succeeded", timeout=240_000)
    page.wait_for_selector("#results-table", timeout=90_000)
    page.wait_for_selector("#job-images img", timeout=90_000)  # reconstruction grid / latent image
    assert "final_eval.probe_l1" in page.text_content("#job-summary")
    assert "probe_l1" in page.inner_text("#results-table")
    assert "Reconstruction at step" in page.inner_text("#job-images")  # the grids say what they show
    assert re.search(r"#jobs/[^/]+$", page.url)  # the job's own address
    # The representation picker follows the queue: the finished run is no longer "queued".
    page.select_option("select[name=kind]", "pose")
    page.wait_for_function(
        "[...document.querySelectorAll('select[name=representation] option')]"
        ".some(o => o.textContent.startsWith('tiny e2e run (') && !o.textContent.includes('starts after'))",
        timeout=10_000,
    )
    page.select_option("select[name=kind]", "pretrain")
    assert "step 3/3" in page.inner_text("#job-progress")
    assert "$ " in page.inner_text("#job-log")  # the streamed log starts with the command line
    page.evaluate("document.querySelector('#page-jobs details').open = false; window.scrollTo(0, 0)")
    page.screenshot(path=str(SCREENSHOTS / "dashboard-jobs.png"), full_page=True)
    head, job = api(server, "/api/jobs")  # newest first
    assert job["state"] == "succeeded" and job["summary"]["steps"] == 3
    assert head["state"] == "cancelled" and head["depends_on"] == job["id"] and head["attempts"] == 0
    assert page.locator(f"{chained} .dependency").inner_text() == "after tiny e2e run"
    assert dialogs == ["prompt", "confirm"]
    # Every screenshot docs/dashboard.md shows was taken just now, by this test (into a temp folder, or
    # into docs/img with `make screenshots`).
    docs = (DOCS_IMG.parent / "dashboard.md").read_text()
    shown = re.findall(r"\]\(img/([^)]+\.png)\)", docs)
    assert len(shown) == 4
    for name in shown:
        assert (SCREENSHOTS / name).stat().st_mtime >= started, f"{name} was not written by this test"
