"""The 3D viewer behind the dashboard's access control: viser listens on 127.0.0.1 only and browsers reach
it at ``/viewer/`` through the service, whose token guards its page and its WebSocket.

Against a real `unit-collect serve --host 0.0.0.0 --token ...` with the real viser server, and, where the
test needs to reach into the scene (count viser's clients, stop viser), the app in-process.
"""

from __future__ import annotations

import ipaddress
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgspec
import pytest
import viser
import zstandard
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from unit_collect.app.service.app import create_app
from unit_collect.app.service.launch import ServerProcess, start_server
from unit_collect.app.service.settings import ServiceSettings

TOKEN = "viewer-t0ken-for-the-tests-0123"
SUBPROTOCOL = f"viser-v{viser.__version__}"  # viser's client sends its version this way
CAMERA = {  # what a browser sends first; viser counts a client as connected from then on
    "type": "ViewerCameraMessage",
    "wxyz": (1.0, 0.0, 0.0, 0.0),
    "position": (0.1, -0.1, 0.1),
    "fov": 1.0,
    "near": 0.01,
    "far": 10.0,
    "image_height": 480,
    "image_width": 640,
    "look_at": (0.0, 0.0, 0.0),
    "up_direction": (0.0, 0.0, 1.0),
}


def other_addresses() -> list[str]:
    """Addresses of this machine that are not 127.0.0.1: 127.0.0.2 (answered by any wildcard bind) and
    the outward IPv4 address, when there is one."""
    found = ["127.0.0.2"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("198.51.100.1", 9))  # a documentation address: picks a route, sends nothing
            outward = probe.getsockname()[0]
        except OSError:  # no route: a machine with loopback only
            outward = None
    if outward and not ipaddress.ip_address(outward).is_loopback:
        found.append(outward)
    return found


def viser_messages(data: bytes) -> list[dict]:
    """Decode one of viser's WebSocket messages: two little-endian sizes, then zstd-compressed msgpack."""
    size, compressed = int.from_bytes(data[:8], "little"), int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[16 : 16 + compressed], max_output_size=size)
    return msgspec.msgpack.decode(inner)["messages"]


def assert_is_our_scene(ws: ClientConnection) -> None:
    """The first message replays the scene: our panel label and our grid, so it is this service's viser."""
    messages = viser_messages(ws.recv(timeout=20))
    labels = [m.get("label") for m in messages if m["type"] == "SetGuiPanelLabelMessage"]
    assert labels == ["UniT Collect"]
    assert any(m["type"] == "GridMessage" and m["name"] == "/grid" for m in messages)


@pytest.fixture(scope="module")
def exposed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    data = tmp_path_factory.mktemp("exposed")
    args = ["--host", "0.0.0.0", "--token", TOKEN, "--sensor", "none", "--mocap", "none"]
    with start_server(data, args=args, wait_for_frames=False) as proc:
        yield proc


@pytest.fixture(scope="module")
def address() -> str:
    """The address the tests reach the exposed dashboard at: the outward one if the machine has one."""
    return other_addresses()[-1]


def dashboard(server: ServerProcess, address: str, scheme: str = "http") -> str:
    port = server.base.rsplit(":", 1)[1]
    return f"{scheme}://{address}:{port}"


def test_viewer_page_needs_the_token(exposed: ServerProcess, address: str) -> None:
    with httpx.Client(base_url=dashboard(exposed, address), trust_env=False, timeout=20) as http:
        for headers in ({}, {"Authorization": "Bearer wrong-token-wrong-token"}):
            refused = http.get("/viewer/", headers=headers)
            assert refused.status_code == 401 and "access token" in refused.json()["detail"]
        assert http.get("/viewer/").status_code == 401  # a refusal set no cookie
        page = http.get(f"/viewer/?token={TOKEN}")  # viser's client, relayed (gzip decoded by httpx)
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert "<title>Viser</title>" in page.text and len(page.content) > 100_000
        # The one change to viser's page: the render-on-demand script, first in <head>.
        assert '<head><script src="/js/viewer-frame.js"></script>' in page.text
        assert "HttpOnly" in page.headers["set-cookie"]
        assert http.get("/viewer/").status_code == 200  # the cookie now suffices, as for the iframe


def test_viewer_websocket_needs_the_token_and_relays_viser(exposed: ServerProcess, address: str) -> None:
    url = dashboard(exposed, address, "ws") + "/viewer"  # where viser's client connects from /viewer/
    auth = {"Authorization": f"Bearer {TOKEN}"}
    for headers, origin, status in (
        ({}, None, 401),
        ({"Authorization": "Bearer wrong-token-wrong-token"}, None, 401),
        (auth, "http://evil.example", 403),  # cross-site WebSocket hijacking
    ):
        with pytest.raises(InvalidStatus) as refused:
            connect(url, additional_headers=headers, origin=origin, subprotocols=[SUBPROTOCOL], proxy=None)
        assert refused.value.response.status_code == status
    for headers in (auth, {"Cookie": f"unit_collect_token={TOKEN}"}):  # API clients, the page's iframe
        with connect(
            url, additional_headers=headers, subprotocols=[SUBPROTOCOL], proxy=None, max_size=None
        ) as ws:
            assert ws.subprotocol == SUBPROTOCOL  # viser's choice, passed back through the relay
            assert_is_our_scene(ws)


def test_viser_is_not_reachable_on_other_addresses(exposed: ServerProcess) -> None:
    info = exposed.get_json("/api/viewer")
    assert info["path"] == "/viewer/"
    viser_port, api_port = info["port"], int(exposed.base.rsplit(":", 1)[1])
    socket.create_connection(("127.0.0.1", viser_port), timeout=5).close()  # it runs, on loopback
    for address in other_addresses():
        socket.create_connection((address, api_port), timeout=5).close()  # the dashboard answers here
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection((address, viser_port), timeout=5)


@pytest.fixture
def with_viewer(tmp_path: Path) -> Iterator[TestClient]:
    settings = ServiceSettings(data_dir=tmp_path, sensor="none", mocap="none", viewer_port=0)
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
        wait_for(lambda: not client.get("/api/health").json()["starting"], 60)  # viser comes up after
        yield client


def wait_for(condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_relay_carries_both_ways_and_closes_both_sides(with_viewer: TestClient) -> None:
    scene = with_viewer.app.state.ctx.scene
    url = "ws://127.0.0.1/viewer"
    with with_viewer.websocket_connect(url, subprotocols=[SUBPROTOCOL]) as ws:
        assert ws.accepted_subprotocol == SUBPROTOCOL
        assert any(m["type"] == "GridMessage" for m in viser_messages(ws.receive_bytes()))
        ws.send_bytes(msgspec.msgpack.encode(CAMERA))  # browser -> viser
        wait_for(lambda: len(scene.server.get_clients()) == 1)
    wait_for(lambda: not scene.server.get_clients())  # the browser left: viser's side was closed too

    with with_viewer.websocket_connect(url, subprotocols=["viser-v0.0.0"]) as ws:
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_bytes()
        assert closed.value.code == 1002 and "Version mismatch" in closed.value.reason  # viser's own close

    with with_viewer.websocket_connect(url, subprotocols=[SUBPROTOCOL]) as ws:
        ws.receive_bytes()
        scene.server.stop()  # viser goes away: the browser's side is closed, not left hanging
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_bytes()
        assert closed.value.code == 1001

    down = with_viewer.get("/viewer/")
    assert down.status_code == 502 and "does not answer" in down.json()["detail"]
    with pytest.raises(WebSocketDenialResponse) as refused, with_viewer.websocket_connect(url):
        pass
    assert refused.value.status_code == 502 and b"does not answer" in refused.value.content


def test_viewer_off_is_a_clear_503(client: TestClient) -> None:
    off = client.get("/viewer/")
    assert off.status_code == 503 and "--no-viewer" in off.json()["detail"]
    with pytest.raises(WebSocketDenialResponse) as refused, client.websocket_connect("ws://127.0.0.1/viewer"):
        pass
    assert refused.value.status_code == 503 and b"--no-viewer" in refused.value.content
