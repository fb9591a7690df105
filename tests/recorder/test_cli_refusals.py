"""Bad input to `record`, `sim-motive`, `sim-dataset`, `bench capture` and `devices`, as a new user types
it: real subprocesses, one `error: ...` line (no traceback, no pydantic dump), exit 2, nothing left behind."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from tactile_frames import write_frames

from hardware.natnet.client import probe_natnet
from unit_collect.app.recorder import TAG_MOCAP_SILENT
from unit_collect.core.conventions import TIMESTAMP_KEY
from unit_collect.core.store import EpisodeStore

CLI = str(Path(sys.executable).with_name("unit-collect"))


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CLI, *args], capture_output=True, text=True, timeout=timeout)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _one_error_line(run: subprocess.CompletedProcess[str], starts: str) -> str:
    assert run.returncode == 2, (run.stdout, run.stderr[-3000:])
    assert "Traceback" not in run.stderr and "validation error" not in run.stderr, run.stderr
    errors = [line for line in run.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith(starts), run.stderr
    return errors[0]


@pytest.fixture
def frames(tmp_path: Path) -> Path:
    """A folder of stored-size tactile frames: the `video:` sensor replays them (no taxim start-up)."""
    return write_frames(tmp_path / "frames")


@pytest.mark.parametrize("duration", ["inf", "1e308", "nan"])
def test_record_refuses_an_unbounded_duration_and_leaves_nothing(tmp_path: Path, duration: str) -> None:
    dataset = tmp_path / "d"
    run = _run("record", str(dataset), "--object", "ball", "--duration", duration, "--mocap", "none")
    _one_error_line(run, "error: --duration: ")
    assert "out of range (allowed: > 0 and <= 86400 s" in run.stderr
    assert not dataset.exists()


@pytest.mark.parametrize(
    ("args", "starts"),
    [
        (["--mocap-rate", "0"], "error: --mocap-rate: 0.0 is out of range (allowed: > 0"),
        (["--motion", "bogus"], "error: --motion: unknown value 'bogus' (allowed: press,"),
        (["--sim-render-size", "100000x100000"], "error: --sim-render-size: '100000x100000' is too large"),
    ],
    ids=["mocap-rate", "motion", "render-size"],
)
def test_record_option_errors_are_one_line(tmp_path: Path, args: list[str], starts: str) -> None:
    dataset = tmp_path / "d"
    _one_error_line(_run("record", str(dataset), "--object", "ball", "--duration", "1", *args), starts)
    assert not dataset.exists()


@pytest.mark.parametrize("value", ["fast", "-30"])
@pytest.mark.parametrize("command", ["record", "serve"])
def test_a_bad_device_niceness_is_refused_before_anything_starts(
    tmp_path: Path, frames: Path, command: str, value: str
) -> None:
    """UNIT_COLLECT_DEVICE_NICE (hardware.priority) is checked at start: one line naming the variable."""
    args = {
        "record": [
            "record",
            str(tmp_path / "d"),
            "--object",
            "ball",
            "--duration",
            "1",
            "--mocap",
            "none",
            "--sensor",
            f"video:{frames}",
        ],
        "serve": [
            "serve",
            "--data",
            str(tmp_path / "data"),
            "--sensor",
            "none",
            "--mocap",
            "sim",
            "--port",
            "0",
        ],
    }[command]
    env = {**os.environ, "UNIT_COLLECT_DEVICE_NICE": value}
    run = subprocess.run([CLI, *args], capture_output=True, text=True, timeout=300, env=env)
    line = _one_error_line(run, "error: ")
    assert f"UNIT_COLLECT_DEVICE_NICE='{value}': a niceness is an integer from -20 to 19" in line
    assert not (tmp_path / "d").exists() and not (tmp_path / "data" / "datasets").exists()


@pytest.mark.parametrize("command", ["record", "sim-dataset"])
def test_a_file_is_not_a_dataset(tmp_path: Path, command: str) -> None:
    afile = tmp_path / "afile"
    afile.write_text("")
    extra = ["--object", "ball", "--duration", "1", "--mocap", "none"] if command == "record" else []
    line = _one_error_line(_run(command, str(afile), *extra), "error: ")
    assert line == f"error: {afile} is a file, not a dataset directory"
    assert afile.read_text() == ""


@pytest.mark.parametrize(
    "args",
    [
        ["record", "--object", "ball", "--duration", "1", "--mocap", "none"],
        ["sim-dataset"],
        ["sim-dataset", "--append"],
    ],
    ids=["record", "sim-dataset", "sim-dataset-append"],
)
def test_a_dataset_under_a_file_is_refused_without_a_wrong_hint(tmp_path: Path, args: list[str]) -> None:
    """It used to say "pass --append" even with --append."""
    afile = tmp_path / "afile"
    afile.write_text("")
    target = afile / "ds"
    line = _one_error_line(_run(args[0], str(target), *args[1:]), "error: ")
    assert line == f"error: {target} cannot be a dataset directory: {afile} is a file, not a directory"
    assert "--append" not in line and afile.read_text() == ""


def test_sim_motive_refusals_are_one_line() -> None:
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    busy = taken.getsockname()[1]
    try:
        cases = [
            (["--object", "bogus"], "error: --object: unknown object 'bogus'"),
            (
                ["--command-port", "15700", "--data-port", "15700"],
                "error: the command and data ports are both",
            ),
            (["--command-port", str(busy), "--data-port", "0"], "error: simulated Motive cannot bind"),
            (
                ["--host", "nohost.invalid", "--command-port", "0", "--data-port", "0"],
                "error: simulated Motive",
            ),
            (
                ["--host", "10.255.255.1", "--command-port", "0", "--data-port", "0"],
                "error: simulated Motive",
            ),
            (["--start-time", "nan"], "error: --start-time: "),
            (["--start-time", "-1e20"], "error: --start-time: -1e+20 is out of range"),
        ]
        lines = [_one_error_line(_run("sim-motive", *args, timeout=30), starts) for args, starts in cases]
    finally:
        taken.close()
    assert "ports must differ" in lines[1] and "Address already in use" in lines[2]
    assert "cannot resolve the host 'nohost.invalid'" in lines[3]
    assert "10.255.255.1 is not an address of this machine" in lines[4]


def test_sim_motive_on_any_free_ports_says_which() -> None:
    proc = subprocess.Popen(
        [CLI, "sim-motive", "--command-port", "0", "--data-port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        found = re.search(r"simulated Motive on 127\.0\.0\.1:(\d+)/(\d+)", line)
        assert found, line
        command_port, data_port = map(int, found.groups())
        assert command_port > 0 and data_port > 0 and command_port != data_port
        info = probe_natnet("127.0.0.1", command_port, timeout_s=2.0)  # the printed port is the real one
        assert info.data_port == data_port
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


@pytest.mark.parametrize(
    ("args", "starts"),
    [
        (["--rate", "0"], "error: --rate: 0.0 is out of range"),
        (["--rate", "nan"], "error: --rate: nan is out of range"),
        (["--mocap-rate", "0"], "error: --mocap-rate: 0.0 is out of range"),
    ],
)
def test_bench_capture_checks_its_options_first(args: list[str], starts: str) -> None:
    _one_error_line(_run("bench", "capture", "--minutes", "0.02", "--no-decode", "--no-parse", *args), starts)


def test_bench_capture_refuses_a_json_path_that_is_a_folder_before_the_run(tmp_path: Path) -> None:
    line = _one_error_line(_run("bench", "capture", "--json-out", str(tmp_path)), "error: --json-out: ")
    assert "is a folder" in line


@pytest.fixture
def multicast_motive():
    """`unit-collect sim-motive --multicast` on free ports; yields its command port."""
    proc = subprocess.Popen(
        [CLI, "sim-motive", "--multicast", "--command-port", "0", "--data-port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        found = re.search(r":(\d+)/\d+", proc.stdout.readline())
        assert found
        yield int(found.group(1))
    finally:
        proc.kill()
        proc.wait()


def test_devices_applies_the_spec_options_in_multicast(multicast_motive: int) -> None:
    """local= names the interface that joins the group; the same parser as `record --mocap`."""
    spec = f"NATNET://127.0.0.1:{multicast_motive}?multicast=1&local=127.0.0.1"  # the scheme in any case
    run = _run("devices", "--natnet", spec, "--listen", "10")  # a starved host may stream late
    assert run.returncode == 0, run.stdout + run.stderr[-2000:]
    assert "multicast 239.255.42.99" in run.stdout
    frames = re.search(r"(\d+) frames in 10 s", run.stdout)
    assert frames and int(frames.group(1)) > 0, run.stdout  # the rate itself is a bench figure


def test_devices_says_ipv6_is_not_supported() -> None:
    line = _one_error_line(_run("devices", "--natnet", "[::1]:1510"), "error: --natnet: ")
    assert "IPv6" in line and "cannot resolve" not in line


def test_a_two_body_episode_into_a_single_body_dataset_is_refused(tmp_path: Path, frames: Path) -> None:
    dataset = tmp_path / "sb"
    base = ["record", str(dataset), "--object", "usb_plug", "--duration", "1", "--sensor", f"video:{frames}"]
    first = _run(*base, "--mocap", "sim", "--sensor-body", "none")
    assert first.returncode == 0, first.stderr[-3000:]
    with EpisodeStore.open(dataset) as store:
        assert store.conventions["pose_frame"] == "world"
        assert store.episode_meta(0).extra["pose_frame"] == "world"
    line = _one_error_line(_run(*base, "--mocap", "sim"), "error: ")
    assert "holds world-frame poses" in line and "--sensor-body none" in line
    with EpisodeStore.open(dataset) as store:
        assert store.n_episodes == 1


def test_a_server_that_never_streams_tags_the_episode_mocap_silent(tmp_path: Path, frames: Path) -> None:
    """Motive answers (server info, model definitions) but no frame ever arrives: the episode is tagged
    mocap_silent, and no "server restarted" warning misleads."""
    port = _free_udp_port()
    motive = subprocess.Popen(
        [CLI, "sim-motive", "--command-port", str(port), "--data-port", "0", "--loss-prob", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert motive.stdout is not None and "simulated Motive on" in motive.stdout.readline()
        dataset = tmp_path / "silent"
        run = _run(
            "record", str(dataset), "--object", "usb_plug", "--duration", "2", "--sensor", f"video:{frames}",
            "--mocap", f"natnet://127.0.0.1:{port}",
        )  # fmt: skip
    finally:
        motive.kill()
        motive.wait()
    assert run.returncode == 0, run.stderr[-3000:]
    assert f"tags {TAG_MOCAP_SILENT}" in run.stdout
    assert "restarted" not in run.stderr
    with EpisodeStore.open(dataset) as store:
        meta = store.episode_meta(0)
        assert TAG_MOCAP_SILENT in meta.tags and meta.extra["recording"]["pose_valid_fraction"] == 0.0
        assert len(store.episode(0)[TIMESTAMP_KEY]) > 0
