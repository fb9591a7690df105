"""The dashboard shows SLURM jobs as it shows local ones: a real `unit-collect serve --executor slurm`
against the test cluster, driven in Chromium: the Jobs form has the cluster's resources, a tiny
pretraining launched there trains on the cluster, and its progress, log and results stream into the page."""

from __future__ import annotations

import json
import urllib.request

import pytest
from executor_helpers import make_dataset, point_at, slurm_config

from unit_collect.app.service.bench import launch_chromium
from unit_collect.app.service.launch import start_server

pytestmark = [pytest.mark.slow, pytest.mark.browser]


def test_a_slurm_job_launched_from_the_jobs_page_streams_like_a_local_one(
    slurm_cluster, tmp_path, monkeypatch
) -> None:
    from playwright.sync_api import sync_playwright

    point_at(slurm_cluster, monkeypatch)  # the server (a subprocess) inherits SLURM_CONF
    data = tmp_path / "data"
    make_dataset(data / "datasets" / "ds", ["ball", "nut", "ball"])
    config = slurm_config(tmp_path, tmp_path)
    args = ["--sensor", "none", "--mocap", "none", "--no-viewer", "--executor", "slurm"]
    with (
        start_server(data, args=[*args, "--executor-config", str(config)], wait_for_frames=False) as server,
        sync_playwright() as pw,
    ):
        context = launch_chromium(pw, tmp_path / "profile", viewport={"width": 1400, "height": 1000})
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(f"{server.base}/#jobs")
        page.wait_for_selector("body[data-ready=jobs]", timeout=30_000)
        page.select_option("select[name=kind]", "pretrain")
        page.select_option("#page-jobs select[name=dataset]", "ds")
        page.select_option("select[name=preset]", "tiny")
        page.click("text=Configuration (defaults of the preset)")
        page.fill("#cfg-trainer-steps", "4")
        page.fill("#cfg-trainer-log_every", "1")
        page.click("text=Cluster resources (slurm)")
        assert page.input_value("#cfg-time") == "10"  # the config file's default
        page.fill("#cfg-time", "4h")
        page.fill("input[name=name]", "on the cluster")
        page.click("#launch")
        page.wait_for_selector("text=not a SLURM time")  # the server's check, in the page
        page.fill("#cfg-time", "0:20:00")
        page.click("#launch")
        page.wait_for_selector("#job-detail:not([hidden])")
        row = "#job-table tr:has-text('on the cluster')"
        page.wait_for_selector(f"{row} .badge.succeeded", timeout=300_000)
        page.wait_for_selector("#results-table", timeout=30_000)
        assert "final_eval.probe_l1" in page.text_content("#job-summary")  # folded under its <details>
        page.wait_for_selector("#job-images img", timeout=30_000)
        assert "step 4/4" in page.inner_text("#job-progress")
        log = page.inner_text("#job-log")
        assert "$ unit-collect train pretrain" in log and "unit-collect: SLURM job" in log
        with urllib.request.urlopen(server.base + "/api/jobs", timeout=10) as response:
            (job,) = json.loads(response.read())
        assert job["executor"] == "slurm" and job["resources"]["time"] == "0:20:00"
        assert slurm_cluster.state(int(job["external_id"])) == "COMPLETED"
        context.close()
        assert not errors, errors
