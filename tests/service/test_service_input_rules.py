"""One rule for names everywhere (API and CLI), strict class labels, the request-body cap, 405 with
``Allow``, paths from job forms kept inside the data directory or the weights folder."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_helpers import make_dataset

from unit_collect.app.service.app import create_app
from unit_collect.app.service.launch import start_server
from unit_collect.app.service.settings import ServiceSettings
from unit_collect.core.names import InvalidName, check_label

EP = "/api/datasets/ds/episodes/2"
BAD_LABELS = [
    ("   ", "blank"),
    ("a\nb\x00c", "control characters"),
    ("evil\u202egnp.exe", "right-to-left"),
    ("zero\u200bwidth", "invisible"),
    ("../../etc/x", "'/'"),
    ("a\\b", "'\\\\'"),
    ("..", "not a name"),
]


@pytest.mark.parametrize(("text", "words"), BAD_LABELS)
def test_object_names_and_tags_follow_one_rule(client: TestClient, text: str, words: str) -> None:
    for body in ({"object": text}, {"tags": ["ok", text]}):
        response = client.patch(EP, json=body)
        assert response.status_code == 422, response.text
        (problem,) = response.json()["errors"]
        assert words in problem["msg"], problem
        assert "Value error" not in response.text and "should match pattern" not in response.text
    with pytest.raises(InvalidName, match=words.replace("\\\\", "\\\\\\\\")):
        check_label(text, "object name")


def test_labels_are_trimmed_tags_have_no_commas_and_other_scripts_are_fine(client: TestClient) -> None:
    assert client.patch(EP, json={"object": "  Kugel mit Öse  "}).json()["object"] == "Kugel mit Öse"
    assert client.patch(EP, json={"tags": ["草莓", "slip"]}).json()["tags"][:2] == ["草莓", "slip"]
    comma = client.patch(EP, json={"tags": ["a,b"]})
    assert comma.status_code == 422 and "','" in comma.json()["errors"][0]["msg"]


def test_class_label_is_a_real_int_not_a_bool(client: TestClient) -> None:
    for value in (True, False):
        refused = client.patch(EP, json={"class_label": value})
        assert refused.status_code == 422, refused.text
        assert refused.json()["errors"][0]["loc"] == "body.class_label"
    assert client.patch(EP, json={"class_label": 1}).json()["class_label"] == 1
    assert client.patch(EP, json={"class_label": "nut"}).json()["class_label"] == "nut"
    assert client.patch(EP, json={"class_label": " "}).status_code == 422


def test_recording_requests_use_the_same_rule(client: TestClient) -> None:
    for text, _ in BAD_LABELS:
        response = client.post("/api/recording/select", json={"dataset": "ds", "object": text})
        assert response.status_code == 422, (text, response.text)
        start = client.post("/api/recording/start", json={"object": "ball", "tags": [text]})
        assert start.status_code == 422, (text, start.text)


@pytest.mark.parametrize("bad", ["", "../../etc/x", "a\u202eb", " "])
def test_record_cli_refuses_bad_object_names(tmp_path: Path, bad: str) -> None:
    target = tmp_path / "never"
    cli = subprocess.run(
        [sys.executable, "-c", "from unit_collect.app.cli import main; main()", "record", str(target),
         "--object", bad, "--duration", "1", "--sensor", "none"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert cli.returncode == 2 and cli.stderr.startswith("error: --object"), cli.stderr
    assert not target.exists()


@pytest.mark.parametrize(
    ("method", "path", "allow"),
    [
        ("DELETE", "/api/health", "GET"),
        ("PUT", "/api/datasets", "GET, POST"),
        ("GET", "/api/recording/stop", "POST"),
        ("POST", "/api/datasets/ds/episodes/0", "GET, PATCH, DELETE"),
        ("POST", "/index.html", "GET, HEAD"),
    ],
)
def test_405_says_which_methods_are_allowed(client: TestClient, method: str, path: str, allow: str) -> None:
    response = client.request(method, path)
    assert response.status_code == 405 and response.headers["allow"] == allow
    assert allow in response.json()["detail"] and response.json()["errors"] == []


def test_unknown_api_path_is_404_whatever_the_method(client: TestClient) -> None:
    assert client.delete("/api/no-such-thing").status_code == 404


def test_body_over_the_cap_is_refused_before_it_is_read(tmp_path: Path) -> None:
    args = ["--sensor", "none", "--mocap", "none", "--no-viewer"]
    with start_server(tmp_path, args=args, wait_for_frames=False) as server:
        host, port = server.base.split("//")[1].rsplit(":", 1)
        # 100 MB announced, none of it sent: the answer comes at once, the body is never waited for.
        with socket.create_connection((host, int(port)), timeout=20) as sock:
            sock.sendall(
                b"POST /api/datasets HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Content-Length: 104857600\r\n\r\n"
            )
            head = b""
            while b"MiB" not in head:
                part = sock.recv(4096)
                if not part:
                    break
                head += part
        assert head.startswith(b"HTTP/1.1 413") and b"MiB" in head, head
        # No length announced (chunked): refused once past the cap, long before 100 MB went through.
        sent = 0
        chunk = b"x" * 65536
        with socket.create_connection((host, int(port)), timeout=20) as sock:
            sock.sendall(
                b"POST /api/datasets HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Transfer-Encoding: chunked\r\n\r\n"
            )
            sock.settimeout(0.05)
            answer = b""
            deadline = time.monotonic() + 60
            while sent < 100 * 2**20 and time.monotonic() < deadline:
                try:
                    sock.sendall(b"%x\r\n" % len(chunk) + chunk + b"\r\n")
                    sent += len(chunk)
                    answer += sock.recv(4096)
                except (TimeoutError, BlockingIOError):
                    continue
                except OSError:  # the server closed the connection after answering
                    break
                if answer:
                    break
            sock.settimeout(10)
            with contextlib.suppress(OSError):
                answer += sock.recv(4096)
        assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
        assert sent < 8 * 2**20
        assert server.get_json("/api/datasets") == []  # nothing was created
        small = server.post_json("/api/datasets", {"name": "fits"})  # a normal body still works
        assert small["name"] == "fits"


@pytest.fixture(scope="module")
def weights_client(tmp_path_factory: pytest.TempPathFactory) -> TestClient:
    data = tmp_path_factory.mktemp("weights-data")
    make_dataset(data / "datasets" / "ds", ["ball", "nut"])
    (data / "weights").mkdir()
    (data / "weights" / "lpips.pt").write_bytes(b"not really a checkpoint")
    (data / "weights" / "escape.pt").symlink_to("/etc/passwd")
    settings = ServiceSettings(data_dir=data, sensor="none", mocap="none", viewer=False)
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        c.data_dir = data  # type: ignore[attr-defined]
        yield c


@pytest.mark.parametrize("path", ["/etc/passwd", "../../../../etc/passwd", "escape.pt", "~/.ssh/id_rsa"])
def test_form_paths_must_stay_in_the_weights_folder_or_data_dir(
    weights_client: TestClient, path: str
) -> None:
    body = {"kind": "pretrain", "dataset": "ds", "config": {"loss": {"lpips_path": path}}}
    response = weights_client.post("/api/jobs", json=body)
    assert response.status_code == 422, response.text
    (problem,) = response.json()["errors"]
    assert problem["loc"] == "body.config.loss.lpips_path"
    assert "outside" in problem["msg"] or "no file" in problem["msg"]
    assert weights_client.get("/api/jobs").json() == []  # nothing queued


def test_a_weights_file_by_name_is_resolved_into_the_weights_folder(weights_client: TestClient) -> None:
    body = {"kind": "pretrain", "dataset": "ds", "config": {"loss": {"lpips_path": "lpips.pt"}}}
    response = weights_client.post("/api/jobs", json=body)
    assert response.status_code == 201, response.text
    job = response.json()
    weights_client.post(f"/api/jobs/{job['id']}/cancel")
    written = json.loads((Path(job["run_dir"]) / "job_config.json").read_text())
    assert written["loss"]["lpips_path"] == str(weights_client.data_dir / "weights" / "lpips.pt")  # type: ignore[attr-defined]
