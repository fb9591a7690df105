"""Review, labelling, exports, job results and the cross-origin refusal, in Chromium against a real
`unit-collect serve` (simulated Mini + simulated Motive) on a data directory prepared with real stores
and jobs that really ran through the queue (a stand-in trainer; the results are written as the
training jobs write them)."""

from __future__ import annotations

import json
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from unit_collect.app.jobs import JobQueue, build_job_config
from unit_collect.app.service.launch import ServerProcess, start_server
from unit_collect.core.conventions import POSE6D_KEY, POSE_VALID_KEY, TACTILE_KEY, TIMESTAMP_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore

pytestmark = [pytest.mark.browser, pytest.mark.slow]
SERVER_ARGS = ["--sensor", "sim", "--mocap", "sim", "--sim-render-size", "60x80", "--sim-mocap-rate", "30"]
STAND_IN = [sys.executable, str(Path(__file__).parents[1] / "service" / "stand_in_trainer.py")]
N = 20
UNTRACKED = range(8, 12)  # frames of episode 0 whose pose is lost (stored as identity)


def _episode(rng: np.random.Generator, t0: float, lost: range = range(0)) -> dict[str, np.ndarray]:
    pose = np.zeros((N, 7), dtype=np.float32)
    pose[:, 0] = np.linspace(0.001, 0.003, N)
    pose[:, 6] = 1.0
    valid = np.ones(N, dtype=bool)
    for i in lost:
        pose[i] = (0, 0, 0, 0, 0, 0, 1)
        valid[i] = False
    return {
        TACTILE_KEY: rng.integers(0, 255, (N, 240, 320, 3), dtype=np.uint8),
        TIMESTAMP_KEY: t0 + np.arange(N) / 10.0,
        POSE6D_KEY: pose,
        POSE_VALID_KEY: valid,
    }


def _finished_job(queue: JobQueue, data: Path, steps: int, summary: dict, metrics: list[dict]) -> str:
    config = build_job_config("pretrain", dataset=data, overrides={"trainer": {"steps": steps}})
    job = queue.submit("pretrain", config, dataset=data, name=f"run {steps} steps")
    done = queue.wait(job.id, timeout_s=60)
    run = Path(done.run_dir)
    (run / "summary.json").write_text(json.dumps(summary))
    with open(run / "metrics.jsonl", "a") as f:
        for record in metrics:
            f.write(json.dumps(record) + "\n")
    return job.id


@pytest.fixture(scope="module")
def prepared(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServerProcess, dict[str, str]]]:
    data = tmp_path_factory.mktemp("review-data")
    rng = np.random.default_rng(1)
    with EpisodeStore.create(data / "datasets" / "review") as store:
        # Fixed uuids: the stable split (a hash of the uuid) puts none of these on the val side at 0.1.
        first = EpisodeMeta(object="ball", tags=["mocap_silent"], uuid="review-0")
        store.add_episode(_episode(rng, 1.7e9, UNTRACKED), first)
        store.add_episode(_episode(rng, 1.7e9 + 10), EpisodeMeta(object="ball", uuid="review-1"))
        store.add_episode(_episode(rng, 1.7e9 + 20), EpisodeMeta(object="nut", uuid="review-2"))
    EpisodeStore.create(data / "datasets" / "scratch").close()
    queue = JobQueue(data / "jobs.sqlite", data / "runs", command=STAND_IN, poll_s=0.05)
    queue.start()
    try:
        flagged = _finished_job(
            queue, data / "datasets" / "review", 3,
            {"job": "pose", "final": {"rot_mae_rad": 2.05, "pos_mae_mm": 3.0},
             "constant_baseline": {"rot_mae_rad": 1.03, "pos_mae_mm": 4.0}},
            [{"step": 3, "kind": "train", "rec_l1": 0.2, "codebook": 0.01},
             {"step": 3, "kind": "eval", "probe_l1": 0.05}],
        )  # fmt: skip
        other = _finished_job(
            queue, data / "datasets" / "review", 5, {"job": "pose", "final": {"rot_mae_rad": 0.5}}, []
        )
    finally:
        queue.close()
    with start_server(data, args=SERVER_ARGS, timeout_s=600) as proc:  # taxim starts slowly under load
        yield proc, {"flagged": flagged, "other": other}


@pytest.fixture
def server(prepared) -> ServerProcess:  # the page fixture of conftest.py uses it
    return prepared[0]


def api(server: ServerProcess, path: str, body: object | None = None, method: str | None = None) -> object:
    data = json.dumps(body).encode() if body is not None else None
    verb = method or ("POST" if body is not None else "GET")
    request = urllib.request.Request(server.base + path, data=data, method=verb)
    request.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(request, timeout=20) as response:
        return json.loads(response.read())


def open_page(page, server, hash_: str, ready: str, viewer: bool = False) -> None:
    """Open a page; the 3D view hidden unless asked for (software WebGL shares the page's renderer: on a
    loaded machine it slows every step of a test that is not about it)."""
    page.add_init_script(f"localStorage.setItem('viewer.hidden', '{0 if viewer else 1}')")
    page.goto(f"{server.base}/#{hash_}")
    page.wait_for_selector(f"body[data-ready={ready}]", timeout=20_000)


def test_a_page_on_another_origin_cannot_stop_a_recording_or_open_websockets(page, server, tmp_path) -> None:
    api(server, "/api/datasets", {"name": "attacked"})
    api(server, "/api/recording/select", {"dataset": "attacked", "object": "ball"})
    api(server, "/api/recording/start", {"countdown_s": 0})
    target = server.base
    ws_target = target.replace("http://", "ws://")
    attack = f"""
      const report = (what) => parent.postMessage(what, "*");
      fetch("{target}/api/recording/stop", {{method: "POST", mode: "no-cors"}})
        .then(() => report("fetch sent"), () => report("fetch failed"));
      for (const path of ["/ws/live", "/ws/jobs/x"]) {{
        const ws = new WebSocket("{ws_target}" + path);
        ws.onopen = () => report("open " + path);
        ws.onerror = () => report("refused " + path);
      }}
    """
    own_page = attack.replace('parent.postMessage(what, "*")', "results.push(what)")
    (tmp_path / "attack.html").write_text(f"""<!doctype html><html><body>
      <script>window.results = []; addEventListener("message", (e) => results.push(e.data));</script>
      <iframe sandbox="allow-scripts" srcdoc='<script>{attack}</script>'></iframe>
      <form id="f" method="post" action="{target}/api/recording/stop" target="sink"></form>
      <iframe name="sink"></iframe>
      <script>{own_page}
        document.getElementById("f").submit();</script>
    </body></html>""")
    handler = partial(SimpleHTTPRequestHandler, directory=str(tmp_path))
    other = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    try:
        page.goto(f"http://127.0.0.1:{other.server_address[1]}/attack.html")
        # Both the sandboxed frame (Origin: null) and the page itself (another port) report back.
        done = "window.results.filter(r => r.startsWith('refused') || r.startsWith('open')).length >= 4"
        page.wait_for_function(done, timeout=20_000)
        results = page.evaluate("window.results")
        time.sleep(1.0)  # the form post and the no-cors fetches have arrived by now
    finally:
        other.shutdown()
    assert not any(r.startswith("open") for r in results), results
    status = api(server, "/api/recording")
    assert status["health"]["state"] == "recording", "a foreign page stopped the recording"
    log = "\n".join(server.output)
    assert "cross-origin request from an opaque origin" in log  # the sandboxed frame's Origin: null
    assert f"cross-origin request from http://127.0.0.1:{other.server_address[1]}" in log
    api(server, "/api/recording/stop", {})


def test_keyboard_review_moves_through_unreviewed_episodes(page, server) -> None:
    open_page(page, server, "episodes", "episodes")
    page.select_option("#page-episodes select[name=dataset]", "review")
    page.select_option("select[name=review-filter]", "unreviewed")
    page.wait_for_selector("#episode-table tbody tr[data-index='2']")
    assert "unreviewed (3)" in page.inner_text("select[name=review-filter]")
    # Per-episode figures: frames, measured rate, pose-valid %.
    row0 = page.locator("#episode-table tbody tr[data-index='0']")
    assert row0.locator("td.pose-valid").inner_text() == f"{100 * (N - len(UNTRACKED)) / N:.0f} %"
    page.keyboard.press("g")  # the first unreviewed episode
    page.wait_for_selector("#labels h3:has-text('Episode 0')")
    page.keyboard.press("a")  # accept: on to the next unreviewed
    page.wait_for_selector("#labels h3:has-text('Episode 1')")
    page.keyboard.press("n")  # reject
    page.wait_for_selector("#labels h3:has-text('Episode 2')")
    reviews = [e["review"] for e in api(server, "/api/datasets/review/episodes")]
    assert reviews == ["accepted", "rejected", "unreviewed"]
    page.wait_for_function("document.querySelectorAll('#episode-table tbody tr').length === 1")  # filter
    page.select_option("select[name=review-filter]", "all")


def test_untracked_frames_are_shaded_not_plotted_and_quality_tags_stay(page, server) -> None:
    open_page(page, server, "episodes", "episodes")
    page.select_option("#page-episodes select[name=dataset]", "review")
    page.click("#episode-table tbody tr[data-index='0']")
    page.wait_for_function("document.getElementById('pose-plot').plotData?.series.length === 3")
    data = page.evaluate("document.getElementById('pose-plot').plotData")
    x = data["series"][0]["y"]
    assert all(x[i] is None for i in UNTRACKED) and x[0] == pytest.approx(1.0)  # mm, never the identity's 0
    assert any("239,108,0" in shade[2] for shade in data["options"]["shade"])  # untracked: shaded
    assert data["options"]["xLabel"] == "time (s)" and data["options"]["yLabel"] == "position (mm)"
    # Hovering shows the values there.
    box = page.locator("#pose-plot").bounding_box()
    page.mouse.move(box["x"] + box["width"] * 0.2, box["y"] + box["height"] / 2)
    assert "x " in page.inner_text("#plot-tip") and "t " in page.inner_text("#plot-tip")
    # Editing the tags keeps the recorder's quality tag.
    assert page.input_value("#labels input[name=tags]") == ""
    page.fill("#labels input[name=tags]", "slip")
    page.click("#save-labels")
    page.wait_for_selector("text=Labels saved")
    assert api(server, "/api/datasets/review/episodes/0")["tags"] == ["mocap_silent", "slip"]
    # Playback moves the frame on by itself.
    page.click("#episode-table tbody tr[data-index='1']")
    page.wait_for_selector("#labels h3:has-text('Episode 1')")
    page.select_option("select[name=speed]", index=4)  # 4x
    page.click("#play")
    page.wait_for_function(
        "/frame (1[0-9]) /.test(document.getElementById('frame-no').textContent)", timeout=20_000
    )


def test_exports_download(page, server) -> None:
    open_page(page, server, "episodes", "episodes")
    page.select_option("#page-episodes select[name=dataset]", "review")
    page.click("#episode-table tbody tr[data-index='0']")
    page.wait_for_selector("#export-mp4")
    for link, kind in (("#export-csv", "text/csv"), ("#export-mp4", "video/mp4")):
        href = page.get_attribute(link, "href")
        response = page.request.get(server.base + href)
        assert response.status == 200 and response.headers["content-type"].startswith(kind)
    with page.expect_download() as download:
        page.click("#export-png")
    assert download.value.suggested_filename.endswith("position.png")


def test_job_results_flag_a_model_no_better_than_the_baseline(page, server, prepared) -> None:
    jobs = prepared[1]
    open_page(page, server, f"jobs/{jobs['flagged']}", "jobs")  # each job has its own address
    page.wait_for_selector("#job-verdict.bad", timeout=20_000)
    assert "No better than the constant baseline" in page.inner_text("#job-verdict")
    row = page.locator("#results-table tr[data-metric='rot_mae_rad']")
    assert "1.03" in row.inner_text() and "no better" in row.inner_text() and "rad" in row.inner_text()
    better = page.locator("#results-table tr[data-metric='pos_mae_mm']")
    assert "✔ better" in better.inner_text() and "mm" in better.inner_text()
    # Every logged metric can be plotted, and one evaluated once is drawn (as a point).
    keys = page.locator("#curve-keys input").evaluate_all("els => els.map(e => e.value)")
    assert {"rec_l1", "codebook", "probe_l1", "loss"} <= set(keys)
    page.check("#curve-keys input[value=probe_l1]")
    plotted = page.evaluate(
        "document.getElementById('job-curves').plotData.series.map(s => [s.name, s.x.length])"
    )
    assert ["probe_l1", 1] in plotted
    # The other job has no baseline: none is made up.
    open_page(page, server, f"jobs/{jobs['other']}", "jobs")
    # A hash change keeps the document: wait for this job's results to replace the flagged job's.
    page.wait_for_selector("#job-results:has-text('no baseline')")
    page.wait_for_selector("#job-verdict", state="detached")
    # Compare: the config differences of the two runs.
    page.check(f"#job-table tr[data-id='{jobs['flagged']}'] input[type=checkbox]")
    page.check(f"#job-table tr[data-id='{jobs['other']}'] input[type=checkbox]")
    page.wait_for_selector("#config-diff td:has-text('trainer.steps')")


def test_delete_a_job_and_a_dataset_with_confirm_and_undo(page, server, prepared) -> None:
    page.on("dialog", lambda d: d.accept())
    other = prepared[1]["other"]
    open_page(page, server, "jobs", "jobs")
    page.click(f"#job-table tr[data-id='{other}'] button.delete-job")
    page.wait_for_selector(f"#job-table tr[data-id='{other}']", state="detached")
    assert other in api(server, "/api/trash/jobs")
    page.click(".toast button:has-text('Undo')")
    page.wait_for_selector(f"#job-table tr[data-id='{other}']")
    open_page(page, server, "episodes", "episodes")
    page.click(".datasets-panel summary")
    page.fill("input[name=dataset-search]", "scra")
    # The search filters: 'review' goes (the list reloads asynchronously: wait for it), 'scratch' stays.
    page.wait_for_selector("#dataset-table tr[data-name='review']", state="detached")
    page.wait_for_selector("#dataset-table tr[data-name='scratch']")
    page.click("#dataset-table tr[data-name='scratch'] button.delete-dataset")
    page.wait_for_selector(".toast:has-text('Deleted dataset scratch')")
    assert "scratch" not in [d["name"] for d in api(server, "/api/datasets")]
    page.click(".toast:has-text('Deleted dataset scratch') button:has-text('Undo')")
    page.wait_for_selector("text=Dataset scratch restored")
    assert "scratch" in [d["name"] for d in api(server, "/api/datasets")]


def test_split_page_refuses_an_empty_seed_and_warns_about_an_empty_side(page, server) -> None:
    open_page(page, server, "splits", "splits")
    page.select_option("#page-splits select[name=dataset]", "review")
    page.fill("input[name=seed]", "")
    page.click("#preview-split")
    page.wait_for_selector(".toast.error:has-text('Seed: give a whole number')")
    page.fill("input[name=seed]", "1")
    page.select_option("select[name=mode]", "stable")  # by uuid hash: 0.1 of 2 episodes may be none
    page.click("#preview-split")
    page.wait_for_selector("#split-sides")
    assert page.locator("#split-sides tr[data-side='train'] td.minutes").inner_text() != "0.00"
    page.wait_for_selector(".split-warning:has-text('side is empty')")


def test_server_unreachable_is_a_banner(page, server) -> None:
    open_page(page, server, "splits", "splits")
    page.route("**/api/health", lambda route: route.abort())
    page.wait_for_selector("#unreachable:not([hidden]):has-text('Server unreachable')", timeout=15_000)
    page.unroute("**/api/health")
    page.wait_for_selector("#unreachable", state="hidden", timeout=15_000)


def test_3d_view_renders_on_demand_and_pauses_off_screen(page, server) -> None:
    open_page(page, server, "collect", "collect", viewer=True)
    frame = page.frame_locator("#viewer-live")
    frame.locator("canvas").first.wait_for(timeout=60_000)
    viewer = next(f for f in page.frames if "/viewer/" in f.url)
    viewer.wait_for_function("window.unitViewer && window.unitViewer.frames > 5", timeout=60_000)
    first = viewer.evaluate("window.unitViewer.frames")
    time.sleep(3.0)
    live = viewer.evaluate("window.unitViewer.frames") - first
    assert 0 < live <= 3.0 * 12 + 6  # the simulated object moves: drawn, but at most ~10 a second
    page.evaluate("document.body.style.paddingTop = '5000px'; window.scrollTo(0, 0)")  # view off screen
    time.sleep(1.0)
    before = viewer.evaluate("window.unitViewer.frames")
    time.sleep(3.0)
    assert viewer.evaluate("window.unitViewer.frames") - before <= 1


def test_log_axis_ticks_are_decades_and_form_legends_have_no_markup(page, server) -> None:
    open_page(page, server, "jobs", "jobs")
    ticks = page.evaluate(
        """async () => {
          const p = await import('/js/plot.js');
          return {
            wide: p.logTicks(-2.3, 0.1).map((t) => p.formatTick(t, true)),
            narrow: p.logTicks(-0.45, -0.05).map((t) => p.formatTick(t, true)),
            tiny: p.formatTick(-5, true),
          };
        }"""
    )
    assert ticks["wide"] == ["0.01", "0.1", "1"]  # never "1e-0.4"
    assert ticks["narrow"] == ["0.5"] and ticks["tiny"] == "1e-5"
    page.click("text=Configuration (defaults of the preset)")
    form = page.inner_text("#config-form")
    assert ":mod:" not in form and "``" not in form and len(form) > 200
