"""Fixtures of the browser tests: one real `unit-collect serve` (simulated Mini + simulated Motive) per
module, and Debian's Chromium driven by Playwright (headless, fresh profile, no network services)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from unit_collect.app.service.launch import ServerProcess, launch_chromium, start_server
from unit_collect.core.conventions import TACTILE_KEY, TIMESTAMP_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore

# Small renders keep the simulated Mini at 10 Hz on a busy machine (frames are still 240x320).
# A 30 Hz simulated Motive: the servers run for minutes, and 120 Hz costs each a quarter of a core.
SERVER_ARGS = ["--sensor", "sim", "--mocap", "sim", "--sim-render-size", "60x80", "--sim-mocap-rate", "30"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    data = tmp_path_factory.mktemp("dashboard-data")
    # A store outside data/datasets/: the browser test checks the page says where it must go.
    EpisodeStore.create(data / "misplaced").close()
    # A dataset with other frame keys (no poses): the Collect page says this rig cannot record into it.
    with EpisodeStore.create(data / "datasets" / "images_only") as store:
        frames = np.zeros((3, 240, 320, 3), dtype=np.uint8)
        store.add_episode(
            {TACTILE_KEY: frames, TIMESTAMP_KEY: np.arange(3) / 10.0}, EpisodeMeta(object="ball")
        )
    with start_server(data, args=SERVER_ARGS, timeout_s=600) as proc:  # taxim starts slowly under load
        yield proc


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as pw:
        context = launch_chromium(pw, profile, viewport={"width": 1400, "height": 1000})
        yield context
        context.close()


@pytest.fixture
def page(browser: object, server: ServerProcess) -> Iterator[object]:
    page = browser.new_page()  # type: ignore[attr-defined]
    # A loaded 2-core machine (load 10 measured while others test) can block a page for over 30 s, the
    # default: every wait gets 90 s, which a working page never needs and a broken one always exceeds.
    page.set_default_timeout(90_000)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.errors = errors
    yield page
    page.close()
    assert not errors, f"JavaScript errors on the page: {errors}"
