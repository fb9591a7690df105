"""Recording owned by the server, against a real `unit-collect serve` with the simulated Mini and the
simulated Motive: one recording across all clients, live frames over the WebSocket, a viewer that
disconnects changes nothing, the episode is committed to the store."""

from __future__ import annotations

import asyncio
import json
import time
import urllib.error
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import websockets

from unit_collect.service.hub import unpack_frame
from unit_collect.service.launch import ServerProcess, start_server
from unit_collect.store import EpisodeStore

ARGS = ["--sensor", "sim", "--mocap", "sim", "--sim-render-size", "60x80", "--no-viewer"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServerProcess, Path]]:
    data = tmp_path_factory.mktemp("rig")
    with start_server(data, args=ARGS) as proc:
        yield proc, data


async def _frames(url: str, n: int, timeout_s: float = 20.0) -> list[tuple[dict, bytes]]:
    """Connect, take ``n`` binary frames, then drop the connection without a closing handshake."""
    out = []
    ws = await websockets.connect(url, max_size=2**22)
    try:
        async with asyncio.timeout(timeout_s):
            while len(out) < n:
                message = await ws.recv()
                if isinstance(message, bytes):
                    out.append(unpack_frame(message))
    finally:
        ws.transport.abort()  # like a browser tab that is killed
    return out


def test_one_recording_across_clients_survives_a_viewer_dropping(server) -> None:
    proc, data = server
    ws_url = proc.base.replace("http://", "ws://") + "/ws/live"
    status = proc.post_json("/api/recording/select", {"dataset": "rec", "object": "ball"})
    assert status["dataset"] == "rec" and status["health"]["state"] == "idle"
    started = proc.post_json("/api/recording/start", {"countdown_s": 0})
    assert started["health"]["state"] in ("countdown", "recording")
    with pytest.raises(urllib.error.HTTPError) as second:  # another browser tries to record too
        proc.post_json("/api/recording/start", {"countdown_s": 0})
    assert second.value.code == 409 and "one recording at a time" in json.loads(second.value.read())["detail"]

    frames = asyncio.run(_frames(ws_url, 3))
    header, jpeg = frames[-1]
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (240, 320, 3)
    assert header["recording"] is True and len(header["pose"]) == 7
    assert abs(header["t"] - time.time()) < 30  # host epoch seconds

    before = proc.get_json("/api/recording")["health"]["episode_frames"]
    time.sleep(1.5)  # the viewer is gone; the recording goes on
    during = proc.get_json("/api/recording")
    assert during["health"]["state"] == "recording" and during["health"]["episode_frames"] > before

    stopped = proc.post_json("/api/recording/stop")
    result = stopped["last_result"]
    assert stopped["health"]["state"] == "idle" and result["index"] == 0 and result["frames"] > 0
    episodes = proc.get_json("/api/datasets/rec/episodes")
    assert len(episodes) == 1 and episodes[0]["object"] == "ball"
    assert episodes[0]["stored_frames"] == result["frames"]

    discarded = proc.post_json("/api/recording/discard-last")
    assert discarded["health"]["state"] == "idle"
    assert proc.get_json("/api/datasets/rec/episodes") == []
    assert EpisodeStore.open(data / "datasets" / "rec", mode="r").n_episodes == 0


def test_graceful_shutdown_commits_the_episode_in_progress(server) -> None:
    proc, data = server
    proc.post_json("/api/recording/start", {"dataset": "rec", "object": "ball", "countdown_s": 0})
    deadline = time.monotonic() + 20
    while proc.get_json("/api/recording")["health"]["episode_frames"] < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert proc.stop() in (0, 130)  # uvicorn re-raises the SIGINT after its graceful shutdown
    store = EpisodeStore.open(data / "datasets" / "rec", mode="r")
    assert store.n_episodes == 1 and store.episode_meta(0).n_frames >= 2
