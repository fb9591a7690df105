"""Access control: token for the API and the WebSocket, loopback-only Host without a token, no
cross-origin state changes, settings that refuse an exposed interface without a token, and names that
cannot leave the data directory."""

from __future__ import annotations

import urllib.error
import urllib.request
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketDenialResponse

from unit_collect.app.service.app import create_app
from unit_collect.app.service.launch import start_server
from unit_collect.app.service.paths import UnsafePath, safe_child
from unit_collect.app.service.settings import ServiceSettings, UnsafeSettings

TOKEN = "t0ken-for-the-tests-0123456789"


@pytest.fixture(scope="module")
def token_client(data_dir: Path) -> TestClient:
    settings = ServiceSettings(
        data_dir=data_dir, sensor="none", mocap="none", viewer=False, host="0.0.0.0", token=TOKEN
    )
    with TestClient(create_app(settings), base_url="http://rig.lab:8000") as c:
        yield c


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "rig.lab", "::"])
def test_exposed_interface_needs_a_token(host: str) -> None:
    with pytest.raises(UnsafeSettings, match="access token"):
        ServiceSettings(host=host, sensor="none")
    assert ServiceSettings(host=host, sensor="none", token=TOKEN).auth_required


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.2"])
def test_loopback_needs_no_token(host: str) -> None:
    assert not ServiceSettings(host=host, sensor="none").auth_required


def test_api_refuses_without_or_with_a_wrong_token(token_client: TestClient) -> None:
    for headers in ({}, {"Authorization": "Bearer wrong-token-wrong-token"}):
        response = token_client.get("/api/datasets", headers=headers)
        assert response.status_code == 401 and "access token" in response.json()["detail"]
        assert response.json()["errors"] == []  # the API's one error shape
    assert token_client.get("/api/datasets", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200


def test_query_token_sets_a_cookie_that_then_suffices(data_dir: Path) -> None:
    settings = ServiceSettings(
        data_dir=data_dir, sensor="none", mocap="none", viewer=False, host="::", token=TOKEN
    )
    with TestClient(create_app(settings), base_url="http://rig.lab:8000") as c:
        assert c.get("/?token=not-the-token-at-all").status_code == 200  # the page itself is public
        assert c.get("/api/health").status_code == 401  # ... and a wrong token set no cookie
        first = c.get(f"/?token={TOKEN}")
        assert "HttpOnly" in first.headers["set-cookie"]
        assert c.get("/api/health").status_code == 200  # the cookie carries the token from now on


def test_websocket_refuses_without_token(token_client: TestClient) -> None:
    token_client.cookies.clear()
    with pytest.raises(WebSocketDenialResponse) as info, token_client.websocket_connect("/ws/live"):
        pass
    assert info.value.status_code == 401 and "access token" in info.value.json()["detail"]


def test_websocket_accepts_the_token(token_client: TestClient) -> None:
    with token_client.websocket_connect(f"/ws/live?token={TOKEN}") as ws:
        message = ws.receive_json()
    assert message["type"] == "status"


def test_loopback_server_refuses_foreign_host_header(client: TestClient) -> None:
    # DNS rebinding: a page on evil.example resolving to 127.0.0.1 sends Host: evil.example.
    response = client.get("/api/health", headers={"Host": "evil.example"})
    assert response.status_code == 403 and "localhost" in response.json()["detail"]


def test_cross_origin_post_and_websocket_are_refused(client: TestClient) -> None:
    response = client.post("/api/recording/stop", headers={"Origin": "http://evil.example"})
    assert response.status_code == 403 and "cross-origin" in response.json()["detail"]
    local = {"Host": "127.0.0.1"}  # the test client's WebSocket would say Host: testserver
    with (
        pytest.raises(WebSocketDenialResponse) as info,
        client.websocket_connect("/ws/live", headers={**local, "Origin": "http://evil.example"}),
    ):
        pass
    assert info.value.status_code == 403 and "cross-origin" in info.value.json()["detail"]
    with client.websocket_connect("/ws/live", headers={**local, "Origin": "http://127.0.0.1"}) as ws:
        assert ws.receive_json()["type"] == "status"  # same origin: fine
    same = client.post("/api/recording/stop", headers={"Origin": "http://127.0.0.1"})
    assert same.status_code != 403


@pytest.mark.parametrize("name", ["..", "../etc", "a/b", ".hidden", "/abs", "a\\b", "", "x" * 65, "a\0b"])
def test_names_cannot_escape_the_data_dir(tmp_path: Path, name: str) -> None:
    with pytest.raises(UnsafePath):
        safe_child(tmp_path, name)


def test_symlink_out_of_the_data_dir_is_refused(tmp_path: Path) -> None:
    (tmp_path / "root").mkdir()
    (tmp_path / "root" / "evil").symlink_to(tmp_path)
    with pytest.raises(UnsafePath, match="outside"):
        safe_child(tmp_path / "root", "evil")


@pytest.mark.parametrize(
    "path",
    [
        "/api/datasets/../../etc/episodes",
        "/api/datasets/%2e%2e/episodes",
        "/api/datasets/..%2F..%2Fetc/episodes",
        "/api/datasets/.ssh/episodes",
        "/api/jobs/..%2F..%2Fjobs.sqlite/log",
        "/api/jobs/x/image?name=../../jobs.sqlite",
    ],
)
def test_traversal_through_the_api_is_refused(client: TestClient, path: str) -> None:
    response = client.get(path)
    assert 400 <= response.status_code < 500
    assert "jobs.sqlite" not in response.text or response.headers["content-type"].startswith(
        "application/json"
    )


def test_traversal_in_request_bodies_is_refused(client: TestClient) -> None:
    for body in ({"name": "../outside"}, {"name": "..."}, {"name": "a/../../b"}):
        assert client.post("/api/datasets", json=body).status_code == 422
    job = client.post("/api/jobs", json={"kind": "pretrain", "dataset": "../../etc"})
    assert job.status_code == 422


def test_serve_on_all_interfaces_generates_and_requires_a_token(tmp_path: Path) -> None:
    args = ["--host", "0.0.0.0", "--sensor", "none", "--mocap", "none", "--no-viewer"]
    with start_server(tmp_path, args=args, wait_for_frames=False) as server:
        assert server.token and len(server.token) >= 16  # printed in the URL at start
        # The URL printed is one a colleague can open (not loopback), then the local one.
        host = server.base.split("//")[1].rsplit(":", 1)[0]
        assert host not in ("127.0.0.1", "0.0.0.0", "localhost")
        assert any(line.startswith("on this machine: http://127.0.0.1:") for line in server.output)
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(server.base + "/api/health", timeout=10)
        assert refused.value.code == 401
        assert server.get_json("/api/health")["auth_required"] is True  # with the token: fine


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "null"},  # a sandboxed iframe, a data: URL, a local file
        {"Origin": "NULL"},
        {"Origin": "http://127.0.0.1:9999"},  # another port of this machine is another origin
        {"Sec-Fetch-Site": "cross-site"},
        {"Sec-Fetch-Site": "same-site"},  # e.g. a page on another port; the browser says so itself
    ],
)
def test_foreign_pages_can_neither_change_state_nor_open_websockets(
    client: TestClient, data_dir: Path, headers: dict[str, str]
) -> None:
    for path in ("/api/recording/stop", "/api/datasets", "/api/jobs/x/cancel"):
        response = client.post(path, headers=headers, json={"name": "never"})
        assert response.status_code == 403, (path, response.text)
        assert "cross-origin" in response.json()["detail"]
    assert (
        client.patch("/api/datasets/ds/episodes/0", headers=headers, json={"notes": "x"}).status_code == 403
    )
    local = {"Host": "127.0.0.1"}
    for path in ("/ws/live", "/ws/jobs/x", "/viewer"):
        with (
            pytest.raises(WebSocketDenialResponse) as info,
            client.websocket_connect(path, headers={**local, **headers}),
        ):
            pass
        assert info.value.status_code == 403, path
    assert not (data_dir / "datasets" / "never").exists()


def test_own_pages_still_work(client: TestClient) -> None:
    own = {"Origin": "http://127.0.0.1", "Sec-Fetch-Site": "same-origin"}
    assert client.post("/api/recording/stop", headers=own).status_code == 503  # no sensor: not refused
    reads = client.get("/api/health", headers={"Sec-Fetch-Site": "cross-site"})
    assert reads.status_code == 200  # reading is fine: the browser keeps another page from seeing it
