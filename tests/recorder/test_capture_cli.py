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


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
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
    assert proc.wait(timeout=10) == 0


def test_devices_names_an_absent_server() -> None:
    from typer.testing import CliRunner

    from unit_collect.cli import app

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

    from unit_collect.cli import app

    base = ["record", str(tmp_path / "d"), "--duration", "1", "--mocap", "none"]
    if "--object" not in args:
        base += ["--object", "ball"]
    result = CliRunner().invoke(app, [*base, *args])  # in-process: these fail before any device starts
    assert result.exit_code == 2, result.output
    assert message in result.output
