"""Recording owned by the server, against a real `unit-collect serve` with the simulated Mini and the
simulated Motive: one recording across all clients, live frames over the WebSocket, a viewer that
disconnects changes nothing, the episode is committed to the store; Discard last touches only the
episode recorded here (soft delete, undoable); a dataset the rig cannot record into is said so."""

from __future__ import annotations

import asyncio
import contextlib
import json
import subprocess
import sys
import threading
import time
import urllib.error
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import websockets
from service_helpers import make_dataset

from unit_collect.app.service.hub import unpack_frame
from unit_collect.app.service.launch import ServerProcess, start_server
from unit_collect.core.store import EpisodeStore

ARGS = ["--sensor", "sim", "--mocap", "sim", "--sim-render-size", "60x80", "--no-viewer"]
# A 30 Hz simulated Motive: the module's server runs for minutes, and 120 Hz costs it a quarter core.
SERVE_ARGS = [*ARGS, "--sim-mocap-rate", "30"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServerProcess, Path]]:
    data = tmp_path_factory.mktemp("rig")
    # An empty dataset (takes any keys), then one written by another tool with other frame keys than
    # this rig's (no true_6Dpose), modified last.
    EpisodeStore.create(data / "datasets" / "empty").close()
    time.sleep(0.05)
    make_dataset(data / "datasets" / "other", ["ball", "nut"])
    # The simulated Mini compiles its renderer at start: a minute on a quiet host, longer on a loaded one.
    with start_server(data, args=SERVE_ARGS, timeout_s=900) as proc:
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


def _refused(call, *args) -> tuple[int, str]:
    with pytest.raises(urllib.error.HTTPError) as refused:
        call(*args)
    return refused.value.code, json.loads(refused.value.read())["detail"]


def test_discard_never_touches_an_episode_this_rig_did_not_record(server) -> None:
    proc, _ = server
    status = proc.get_json("/api/recording")
    # At start the rig picks a dataset it can record into, not the most recent one it cannot.
    assert status["dataset"] == "empty" and status["problem"] is None
    assert status["discardable"] is None
    code, detail = _refused(proc.post_json, "/api/recording/discard-last")
    assert code == 409 and "nothing was recorded" in detail
    # Selecting the other tool's dataset is allowed, but the page and the health hints say why Record
    # will be refused, before it is pressed; and Discard last still leaves its episodes alone.
    selected = proc.post_json("/api/recording/select", {"dataset": "other", "object": "ball"})
    assert "cannot record into 'other'" in selected["problem"] and "other keys" in selected["problem"]
    # Said once, on the Collect page (the recording status), not again in the hints above every page.
    assert not any("cannot record into" in h for h in proc.get_json("/api/health")["hints"])
    assert _refused(proc.post_json, "/api/recording/start", {"countdown_s": 0})[0] == 409
    assert _refused(proc.post_json, "/api/recording/discard-last")[0] == 409
    episodes = proc.get_json("/api/datasets/other/episodes")
    assert len(episodes) == 2 and not any(e["deleted"] for e in episodes)


def _wait_idle(proc: ServerProcess, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        status = proc.get_json("/api/recording")
        if status["health"]["state"] == "idle" or time.monotonic() > deadline:
            return status
        time.sleep(0.2)


def test_one_recording_across_clients_survives_a_viewer_dropping(server) -> None:
    proc, data = server
    ws_url = proc.base.replace("http://", "ws://") + "/ws/live"
    # Selecting a dataset that does not exist is a 404 and creates nothing (a typo must not make a store).
    code, detail = _refused(proc.post_json, "/api/recording/select", {"dataset": "rec", "object": "ball"})
    assert code == 404 and "no dataset 'rec'" in detail and "create it first" in detail
    code, _ = _refused(proc.post_json, "/api/recording/start", {"dataset": "rec", "countdown_s": 0})
    assert code == 404 and not (data / "datasets" / "rec").exists()
    proc.post_json("/api/datasets", {"name": "rec"})  # creating is its own request
    status = proc.post_json("/api/recording/select", {"dataset": "rec", "object": "ball"})
    assert status["dataset"] == "rec" and status["health"]["state"] == "idle"
    started = proc.post_json("/api/recording/start", {"countdown_s": 0})
    assert started["health"]["state"] in ("countdown", "recording")
    with pytest.raises(urllib.error.HTTPError) as second:  # another browser tries to record too
        proc.post_json("/api/recording/start", {"countdown_s": 0})
    assert second.value.code == 409 and "one recording at a time" in json.loads(second.value.read())["detail"]
    # The same from a page that names the dataset it shows: about the recording, not "switching dataset".
    code, detail = _refused(proc.post_json, "/api/recording/start", {"dataset": "rec", "object": "ball"})
    assert code == 409 and "one recording at a time" in detail and "switching" not in detail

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

    assert stopped["discardable"] == 0 and stopped["health"]["minutes_recorded"] > 0

    # A timed episode that ends by itself is reported like a stopped one (the page toasts it).
    proc.post_json("/api/recording/start", {"countdown_s": 0, "duration_s": 0.5})
    timed = _wait_idle(proc)["last_result"]
    assert timed["index"] == 1 and timed["frames"] > 0 and timed["uuid"]

    # Discard last soft-deletes that episode: listed as deleted, not counted, and undoable.
    minutes = proc.get_json("/api/recording")["health"]["minutes_recorded"]
    discarded = proc.post_json("/api/recording/discard-last")
    assert discarded["discarded"]["index"] == 1 and discarded["discarded"]["deleted"] is True
    assert discarded["discarded"]["uuid"] == timed["uuid"] and discarded["discardable"] is None
    assert discarded["health"]["minutes_recorded"] == pytest.approx(
        minutes - timed["duration_s"] / 60, abs=1e-6
    )
    assert [e["deleted"] for e in proc.get_json("/api/datasets/rec/episodes")] == [False, True]
    code, detail = _refused(proc.post_json, "/api/recording/discard-last")  # not episode 0 next
    assert code == 409 and "discarded already" in detail
    restored = proc.post_json("/api/datasets/rec/episodes/1/undelete")
    assert restored["deleted"] is False
    status = proc.get_json("/api/recording")
    assert status["discardable"] == 1
    assert status["health"]["minutes_recorded"] == pytest.approx(minutes, abs=1e-6)
    proc.post_json("/api/recording/discard-last")
    store = EpisodeStore.open(data / "datasets" / "rec", mode="r")
    assert store.n_episodes == 2 and store.episode_meta(1).deleted and not store.episode_meta(0).deleted


@pytest.mark.slow
def test_the_dashboard_and_the_cli_keep_the_same_provenance(server, tmp_path: Path) -> None:
    """One metadata builder for both front ends: an episode recorded from the dashboard carries every
    field an episode of `unit-collect record` with the same rig carries, with the same values where
    they describe the rig (specs, sensor, capture, recorder settings, scenario fields)."""
    proc, data = server
    proc.post_json("/api/datasets", {"name": "prov"})
    proc.post_json(
        "/api/recording/start",
        {"dataset": "prov", "object": "ball", "countdown_s": 0, "duration_s": 0.5, "operator": "ana",
         "session": "s1", "notes": "n"},
    )  # fmt: skip
    assert _wait_idle(proc)["last_result"]["index"] == 0
    cli = Path(sys.executable).with_name("unit-collect")
    run = subprocess.run(
        [str(cli), "record", str(tmp_path / "prov"), "--object", "ball", "--duration", "0.5",
         "--operator", "ana", "--session", "s1", "--notes", "n", *ARGS[:-1]],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    ours = EpisodeStore.open(data / "datasets" / "prov", mode="r").episode_meta(0)
    theirs = EpisodeStore.open(tmp_path / "prov", mode="r").episode_meta(0)

    def filled(meta) -> set[str]:
        return {k for k, v in meta.model_dump().items() if v not in (None, "", [], {})}

    assert filled(ours) == filled(theirs)
    assert set(ours.extra) == set(theirs.extra) >= {"sensor", "mocap", "capture", "recorder", "scenario"}
    for key in ("sensor", "mocap", "capture", "pose_frame"):
        assert ours.extra[key] == theirs.extra[key], key
    assert set(ours.extra["recorder"]) == set(theirs.extra["recorder"])
    assert {k: ours.extra["recorder"][k] for k in ("sensor_body", "object_body", "max_gap_s")} == {
        k: theirs.extra["recorder"][k] for k in ("sensor_body", "object_body", "max_gap_s")
    }
    same = ("object_name", "seed", "motion")
    assert {k: ours.extra["scenario"][k] for k in same} == {k: theirs.extra["scenario"][k] for k in same}
    assert set(ours.extra["recording"]) == set(theirs.extra["recording"]) >= {"frames_lost"}
    assert (ours.sensor_serial, ours.crop_profile, ours.session) == (
        theirs.sensor_serial,
        theirs.crop_profile,
        "s1",
    )
    assert set(ours.camera) == set(theirs.camera)


def test_graceful_shutdown_commits_the_episode_in_progress(server) -> None:
    proc, data = server
    proc.post_json("/api/datasets", {"name": "shutdown"})
    proc.post_json("/api/recording/start", {"dataset": "shutdown", "object": "ball", "countdown_s": 0})
    deadline = time.monotonic() + 20
    while proc.get_json("/api/recording")["health"]["episode_frames"] < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    # A viewer on the endless MJPEG stream must not hold the shutdown (it did, for minutes).
    mjpeg_bytes = [0]

    def watch() -> None:
        token = f"?token={proc.token}" if proc.token else ""
        with (
            contextlib.suppress(httpx.HTTPError),
            httpx.stream("GET", f"{proc.base}/api/live.mjpeg{token}", timeout=60) as response,
        ):
            for chunk in response.iter_bytes():
                mjpeg_bytes[0] += len(chunk)

    viewer = threading.Thread(target=watch, daemon=True)
    viewer.start()
    deadline = time.monotonic() + 20
    while mjpeg_bytes[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert mjpeg_bytes[0] > 0, "the MJPEG stream sent nothing"
    # SIGINT; a shutdown still waiting after 20 s is SIGKILLed (returncode -9) and fails here.
    assert proc.stop() in (0, 130)  # uvicorn re-raises the SIGINT after its graceful shutdown
    store = EpisodeStore.open(data / "datasets" / "shutdown", mode="r")
    assert store.n_episodes == 1 and store.episode_meta(0).n_frames >= 2
