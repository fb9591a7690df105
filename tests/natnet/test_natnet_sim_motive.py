"""The simulated Motive as a server: commands, rates, determinism, the blocking runner, bad configs."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from natnet_helpers import until
from pydantic import ValidationError

from hardware.errors import DeviceNotFound
from hardware.mocap import MocapFrame
from hardware.natnet import protocol as nn
from hardware.natnet.bench import bench_parse
from hardware.natnet.client import probe_natnet
from hardware.natnet.sim_motive import SimMotiveConfig, run_sim_motive


def _ask(motive, message_id: int, text: str = "") -> tuple[int, memoryview]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.settimeout(10.0)  # answered at once on a quiet host
        s.sendto(nn.pack_request(message_id, text), (motive.host, motive.command_port))
        return nn.parse_header(s.recv(65536))
    finally:
        s.close()


def test_commands_are_answered_like_motive(start_motive) -> None:
    motive = start_motive(sensor_body="gel", object_body="allen_key", natnet_version=(4, 2))
    message_id, payload = _ask(motive, nn.MessageId.REQUEST_MODEL_DEF)
    assert message_id == nn.MessageId.MODEL_DEF
    defs = nn.parse_model_defs(payload, (4, 2))
    assert defs.rigid_body_ids() == {"gel": 1, "allen_key": 2}
    assert len(defs.rigid_bodies[0].marker_positions) == 4 and defs.marker_sets[0].name == "gel"
    assert _ask(motive, nn.MessageId.REQUEST, "TimelinePlay") == (
        nn.MessageId.RESPONSE,
        memoryview(b"\0" * 4),
    )
    assert _ask(motive, 42)[0] == nn.MessageId.UNRECOGNIZED_REQUEST
    time.sleep(0.05)
    message_id, payload = _ask(motive, nn.MessageId.REQUEST_FRAME)
    assert message_id == nn.MessageId.FRAME_OF_DATA and nn.parse_frame(payload, (4, 2)).frame_number >= 1


def test_frames_follow_the_camera_clock_at_360_hz(start_motive, connect_client) -> None:
    motive = start_motive(rate_hz=360)
    client = connect_client(motive)
    frames: list[MocapFrame] = []
    client.add_listener(frames.append)
    assert until(lambda: len(frames) >= 30, 30.0)  # 0.08 s at 360 Hz; the bound only catches a hang
    frames = frames[:]
    n = np.array([f.frame_number for f in frames], float)
    t = np.array([f.t_exposure for f in frames])
    assert np.all(np.diff(n) > 0)
    # exposure times are on the camera's schedule: exactly 1/360 s per frame number (the median step:
    # the clock estimate may improve a few times in the window, on a loaded host more often)
    assert np.median(np.diff(t) / np.diff(n)) == pytest.approx(1 / 360, rel=1e-3)
    truth = np.array([motive.exposure_time(int(k)) for k in n])
    assert np.median(np.abs(t - truth)) < 1e-3


def test_faults_are_deterministic_for_a_seed(start_motive, connect_client) -> None:
    received, late = [], []
    for _ in range(2):
        motive = start_motive(rate_hz=360, loss_prob=0.3, dropout_prob=0.02, seed=7)
        client = connect_client(motive)
        frames: list[MocapFrame] = []
        client.add_listener(frames.append)
        deadline = time.monotonic() + 10.0  # ~0.35 s on a quiet host; a loaded one delivers slower
        while len(frames) < 100 and time.monotonic() < deadline:
            time.sleep(0.05)
        client.disconnect()
        motive.stop()
        received.append({f.frame_number: f.bodies["sensor"].valid for f in frames})
        # Frames missed but not by the seed's draws: skipped by a stalled sender, or lost on the way.
        late.append(motive.frames_late + max(0, client.stats().drops - motive.frames_lost))
    lo = max(min(r) for r in received)
    hi = min(max(r) for r in received)
    assert hi - lo > 20
    a, b = ({k: v for k, v in r.items() if lo <= k <= hi} for r in received)
    common = set(a) & set(b)
    assert len(common) > 10 and {k: a[k] for k in common} == {k: b[k] for k in common}, "same drop-outs"
    # The same packets are lost, but for those a stalled sender (a loaded host) skipped: at most that many.
    assert len(set(a) - set(b)) <= late[1] and len(set(b) - set(a)) <= late[0]
    assert len(a) < hi - lo + 1, "with 30 % loss some frames are missing"


def test_run_sim_motive_blocks_until_stopped() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    stop = threading.Event()
    thread = threading.Thread(
        target=run_sim_motive,
        kwargs={"host": "127.0.0.1", "command_port": port, "data_port": 0, "rate_hz": 60, "stop_event": stop},
    )
    thread.start()
    try:
        info = None
        deadline = time.monotonic() + 3.0
        while info is None and time.monotonic() < deadline:
            try:
                info = probe_natnet("127.0.0.1", port, timeout_s=0.3)
            except DeviceNotFound:  # not listening yet; any other error is a failure
                time.sleep(0.05)
        assert info is not None and info.version == (4, 1)
        assert thread.is_alive()
    finally:
        stop.set()
        thread.join(3.0)
    assert not thread.is_alive()


def test_port_in_use_is_a_clear_error(start_motive) -> None:
    first = start_motive()
    with pytest.raises(OSError, match=r"cannot bind 127\.0\.0\.1 ports .*another sim-motive"):
        start_motive(command_port=first.command_port)


def test_bad_configs_are_refused() -> None:
    with pytest.raises(ValidationError, match="less than or equal to 360"):
        SimMotiveConfig(rate_hz=500)
    with pytest.raises(ValidationError, match=r"outside 3\.0 to 4\.2"):
        SimMotiveConfig(natnet_version=(2, 9))
    with pytest.raises(ValidationError, match="must differ"):
        SimMotiveConfig(sensor_body="a", object_body="a")
    with pytest.raises(ValidationError, match="Extra inputs"):
        SimMotiveConfig(colour="red")


def test_bench_parse_reports_rates() -> None:
    result = bench_parse(n=200)
    assert result["packet_bytes"] > 300 and result["natnet_version"] == "4.1"
    assert result["ours_frames_per_s"] > 0 and result["client_frames_per_s"] > 0
    assert result["natnet_pkg_frames_per_s"] > 0
