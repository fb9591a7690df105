"""`unit-collect sim-motive`, `devices` and the record command's refusals, as real subprocesses."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

CLI = str(Path(sys.executable).with_name("unit-collect"))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CLI, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def sim_motive():
    """A `unit-collect sim-motive` process on free ports; yields its command port."""
    port = _free_udp_port()
    data_port = _free_udp_port()
    proc = subprocess.Popen(
        [
            CLI,
            "sim-motive",
            "--command-port",
            str(port),
            "--data-port",
            str(data_port),
            "--object",
            "usb_plug",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert "simulated Motive on" in proc.stdout.readline()
        time.sleep(0.5)  # the line is printed just before the sockets open
        yield port, proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def test_devices_tests_a_natnet_server_and_sim_motive_stops_on_sigterm(sim_motive) -> None:
    port, proc = sim_motive
    run = _run("devices", "--natnet", f"127.0.0.1:{port}")
    assert run.returncode == 0, run.stderr[-2000:]
    assert "sensor  sim" in run.stdout
    assert "NatNet 4.1, unicast" in run.stdout
    assert "sensor tracked" in run.stdout and "usb_plug tracked" in run.stdout
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0


def test_devices_names_an_absent_server() -> None:
    from typer.testing import CliRunner

    from unit_collect.app.cli import app

    port = _free_udp_port()
    result = CliRunner().invoke(app, ["devices", "--natnet", f"127.0.0.1:{port}", "--timeout", "0.5"])
    assert result.exit_code == 1
    assert f"no NatNet server at 127.0.0.1:{port}" in result.output


def test_record_refuses_an_unknown_rigid_body(sim_motive, tmp_path: Path) -> None:
    port, _ = sim_motive
    run = _run(
        "record", str(tmp_path / "d"), "--object", "usb_plug", "--duration", "1",
        "--mocap", f"natnet://127.0.0.1:{port}", "--object-body", "teapot",
    )  # fmt: skip
    assert run.returncode == 2
    assert "teapot" in run.stderr and "usb_plug" in run.stderr  # names what Motive has


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--mocap", "bogus"], "unknown mocap spec"),
        (["--sensor", "camera7"], "unknown sensor spec"),
        (["--object", "teapot", "--sensor", "sim"], "known: ball"),
        (["--object", "ball", "--rate", "50"], "exceeds the frame rate"),
        (["--object", "ball", "--sim-render-size", "big"], "HEIGHTxWIDTH"),
    ],
)
def test_record_refuses_bad_input_clearly(tmp_path: Path, args: list[str], message: str) -> None:
    from typer.testing import CliRunner

    from unit_collect.app.cli import app

    base = ["record", str(tmp_path / "d"), "--duration", "1", "--mocap", "none"]
    if "--object" not in args:
        base += ["--object", "ball"]
    result = CliRunner().invoke(app, [*base, *args])  # in-process: these fail before any device starts
    assert result.exit_code == 2, result.output
    assert message in result.output


def _invoke(*args: str):
    from typer.testing import CliRunner

    from unit_collect.app.cli import app

    return CliRunner().invoke(app, list(args))


@pytest.mark.parametrize(
    ("port", "why"), [("99999", "out of range"), ("0", "out of range"), ("abc", "not a number")]
)
def test_devices_refuses_a_bad_port_in_one_line(port: str, why: str) -> None:
    result = _invoke("devices", "--natnet", f"127.0.0.1:{port}", "--timeout", "0.2")
    assert result.exit_code == 2, result.output
    assert f"error: --natnet: mocap spec '127.0.0.1:{port}': port" in result.output and why in result.output
    assert "Traceback" not in result.output and isinstance(result.exception, SystemExit)


def test_devices_says_an_unknown_host_does_not_resolve() -> None:
    result = _invoke("devices", "--natnet", "nohost.invalid", "--timeout", "0.2")
    assert result.exit_code == 1
    assert "cannot resolve the host name 'nohost.invalid'" in result.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sensor", "gelsight:NOPE", "--mocap", "none"], "NOPE"),
        (["--sensor", "video:/nonexistent/press.avi", "--mocap", "none"], "no such file or folder"),
        (["--sensor", "sim", "--mocap", "natnet://nohost.invalid"], "cannot resolve the host name"),
        (["--sensor", "sim", "--mocap", "natnet://127.0.0.1:{port}"], "no NatNet server answered"),
        (["--sensor", "sim", "--mocap", "natnet://127.0.0.1:99999"], "port 99999 is out of range"),
    ],
    ids=["no-gelsight", "no-video", "unknown-host", "no-server", "bad-port"],
)
def test_a_failed_record_leaves_no_dataset_behind(tmp_path: Path, args: list[str], message: str) -> None:
    dataset = tmp_path / "d"
    args = [a.replace("{port}", str(_free_udp_port())) for a in args]
    result = _invoke("record", str(dataset), "--object", "ball", "--duration", "1", *args)
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not dataset.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["record", "D", "--object", "ball", "--duration", "1", "--rate", "1000"],
            "error: --rate: 1000.0 is out of range (allowed: <= 60",
        ),
        (["sim-motive", "--rate", "1000"], "error: --rate: 1000.0 is out of range (allowed: <= 360"),
        (
            ["sim-dataset", "D", "--motion", "bogus"],
            "error: --motion: unknown value 'bogus' (allowed: press,",
        ),
        (
            ["sim-dataset", "D", "--image-codec", "webp"],
            "error: --image-codec: unknown value 'webp' (allowed:",
        ),
        (["sim-dataset", "D", "--objects", ""], "error: --objects: name at least one object (allowed: ball,"),
    ],
    ids=["record-rate", "sim-motive-rate", "motion", "codec", "no-objects"],
)
def test_invalid_options_give_one_error_line(tmp_path: Path, args: list[str], message: str) -> None:
    args = [str(tmp_path / "d") if a == "D" else a for a in args]
    result = _invoke(*args)
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), result.output
    assert "validation error" not in result.output
    assert not (tmp_path / "d").exists()


def test_sim_dataset_on_an_existing_dataset_points_to_append(tmp_path: Path) -> None:
    dataset = str(tmp_path / "d")
    first = _invoke("sim-dataset", dataset, "--episodes", "1", "--frames", "1")
    assert first.exit_code == 0, first.output
    again = _invoke("sim-dataset", dataset, "--episodes", "1", "--frames", "1")
    assert again.exit_code == 2
    assert again.output.strip().splitlines()[-1].startswith("error: ") and "--append" in again.output
    assert "exist_ok" not in again.output and "EpisodeStore" not in again.output
    assert _invoke("sim-dataset", dataset, "--episodes", "1", "--frames", "1", "--append").exit_code == 0


def test_record_without_mocap_into_a_dataset_with_poses_is_refused_up_front(tmp_path: Path) -> None:
    """A dataset recorded with mocap has pose keys that a --mocap none rig cannot write: refuse at once."""
    import numpy as np

    from unit_collect.core import conventions as cv
    from unit_collect.core.store import EpisodeStore

    dataset = tmp_path / "d"
    n = 2
    with EpisodeStore.create(dataset) as store:  # the keys `record --sensor sim --mocap sim` writes
        pose = np.tile(np.array([0, 0, 0, 0, 0, 0, 1], np.float32), (n, 1))
        store.add_episode(
            {
                cv.TACTILE_KEY: np.zeros((n, *cv.TACTILE_SHAPE), np.uint8),
                cv.TIMESTAMP_KEY: np.arange(n, dtype=np.float64),
                cv.POSE6D_KEY: pose,
                cv.POSE3D_KEY: pose[:, 3:],
                cv.POSE_VALID_KEY: np.ones(n, bool),
                cv.SHEAR_KEY: np.zeros((n, *cv.MARKER_GRID, 2), np.float32),
                cv.TRUE_POSE6D_KEY: pose,
            },
            {"object": "ball"},
        )
    result = _invoke(
        "record", str(dataset), "--object", "ball", "--duration", "30", "--sensor", "sim", "--mocap", "none"
    )  # fmt: skip
    assert result.exit_code == 2, result.output
    assert "would not write ['3Dpose', '6Dpose', 'pose_valid']" in result.output
    assert "--mocap sim" in result.output and "recording" not in result.output
    with EpisodeStore.open(dataset) as store:
        assert store.n_episodes == 1 and store.n_frames == n  # the dataset is untouched
