"""The dashboard in Firefox (Debian's ESR, over WebDriver BiDi): every page renders with no script
error, the Collect page's live WebSocket streams, and the Episodes page lists a store's episodes."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from firefox_bidi import Firefox

from unit_collect.app.service.launch import ServerProcess, start_server
from unit_collect.core.conventions import TACTILE_KEY, TACTILE_SHAPE, TIMESTAMP_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore

SERVER_ARGS = ["--sensor", "sim", "--mocap", "none", "--sim-render-size", "60x80", "--no-viewer"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ff_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    data = tmp_path_factory.mktemp("firefox-data")
    store = EpisodeStore.create(data / "datasets" / "ff")
    rng = np.random.default_rng(0)
    for obj in ("ball", "nut <b>"):
        frames = rng.integers(0, 255, (4, *TACTILE_SHAPE), dtype=np.uint8)
        store.add_episode(
            {TACTILE_KEY: frames, TIMESTAMP_KEY: 1.7e9 + np.arange(4) / 10.0}, EpisodeMeta(object=obj)
        )
    store.close()
    with start_server(data, args=SERVER_ARGS, timeout_s=600) as proc:
        yield proc


@pytest.fixture(scope="module")
def firefox() -> Iterator[Firefox]:
    ff = Firefox(_free_port())
    try:
        yield ff
    finally:
        ff.close()


@pytest.mark.browser
@pytest.mark.slow
def test_every_page_works_in_firefox(firefox: Firefox, ff_server: ServerProcess, tmp_path: Path) -> None:
    for page in ("collect", "episodes", "splits", "jobs"):
        firefox.goto(f"{ff_server.base}/#{page}")
        assert firefox.wait_for("document.body.dataset.ready || ''") == page
    # Collect: the health line comes over the live WebSocket once frames flow.
    firefox.goto(f"{ff_server.base}/#collect")
    assert "Hz" in firefox.wait_for("document.getElementById('health').textContent.includes('Hz') && "
                                    "document.getElementById('health').textContent")  # fmt: skip
    # Episodes: both episodes listed, the label shown as text (escaped), not as markup.
    firefox.goto(f"{ff_server.base}/#episodes")
    firefox.wait_for("document.body.dataset.ready === 'episodes'")
    text = firefox.wait_for("document.querySelector('main').innerText.includes('nut <b>') && "
                            "document.querySelector('main').innerText")  # fmt: skip
    assert "ball" in text
    assert firefox.evaluate("document.querySelectorAll('main b').length") == 0
    firefox.screenshot(tmp_path / "episodes.png")
    assert (tmp_path / "episodes.png").stat().st_size > 10_000
    assert firefox.errors == [], f"script errors in Firefox: {firefox.errors}"
