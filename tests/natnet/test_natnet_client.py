"""NatNetClient against the simulated Motive over real UDP on loopback (ephemeral ports)."""

from __future__ import annotations

import os
import socket
import threading
import time

import natnet
import numpy as np
import pytest
from natnet_helpers import until

from hardware.errors import DeviceNotFound, UnknownRigidBody
from hardware.mocap import MocapFrame, MocapSpecError, open_mocap
from hardware.natnet import protocol as nn
from hardware.natnet.client import NatNetClient, probe_natnet
from hardware.natnet.sim_motive import SimMotiveConfig
from unit_collect.core import geometry as geo


def _collect(source, seconds: float) -> list[MocapFrame]:
    frames: list[MocapFrame] = []
    source.add_listener(frames.append)
    time.sleep(seconds)
    source.remove_listener(frames.append)
    return frames


@pytest.mark.parametrize(("version", "up"), [((4, 1), "y"), ((3, 0), "y"), ((4, 2), "z")])
def test_poses_match_the_truth_at_exposure_time(version: tuple[int, int], up: str) -> None:
    """Through open_mocap("sim"): real UDP, Motive's Y-up world converted back to Z up, exposure times."""
    sim = SimMotiveConfig(natnet_version=version, up_axis=up, seed=5, motion="slide")
    mocap = open_mocap("sim", sim=sim, bodies=["sensor", "usb_plug"])
    assert mocap.up_axis == up  # Motive set to stream Z up: the client must not rotate again
    with mocap:
        frames = _collect(mocap, 0.5)
        stats = mocap.stats()
        motive = mocap.sim_server  # knows the truth: the scenario and each frame's exposure time
    assert len(frames) >= 20, "the stream should deliver most of 60 frames even on a loaded machine"
    assert stats.natnet_version == f"{version[0]}.{version[1]}" and stats.frames >= len(frames)
    assert sorted(mocap.rigid_bodies) == ["sensor", "usb_plug"]
    time_errors = []
    for f in frames:
        t_true = motive.exposure_time(f.frame_number)
        sensor, obj = motive.scenario.world_poses(t_true)
        assert f.bodies["sensor"].valid and f.bodies["usb_plug"].valid
        for sample, truth in ((f.bodies["sensor"], sensor), (f.bodies["usb_plug"], obj)):
            assert np.abs(sample.pose[:3] - truth[:3]).max() < 1e-6  # float32 on the wire
            assert geo.quat_angle(sample.pose[3:], truth[3:]) < 1e-5
        # the pose time is the cameras' mid-exposure, a few ms before the packet arrived
        assert 0.0 < f.t_received - f.t_exposure < 2.0
        time_errors.append(f.t_exposure - t_true)
        if version >= (4, 1):  # the sim stamps the true exposure time as its precision timestamp
            assert abs(f.precision_timestamp - t_true) < 1e-6
    # The clock conversion is off by the least network delay seen: never early, and (on a quiet host)
    # well under a millisecond; that figure is measured by `bench capture`. Here the bound is one that
    # a loaded 2-core host keeps: far below the packet's own delay, so it is the exposure time.
    assert 0.0 <= np.median(time_errors) < 5e-3 and np.max(np.abs(time_errors)) < 20e-3
    # Latencies are figures of `bench capture`; a starved sender thread makes them large, never negative.
    assert stats.software_latency_ms is not None and 0 < stats.system_latency_ms < 2000
    assert stats.clock_offset_s is not None and stats.tracking == {"sensor": True, "usb_plug": True}


def test_natnet_package_receives_the_same_poses_alongside_ours(start_motive, connect_client) -> None:
    """Two clients at once; the third-party client reads our server's frames like ours does."""
    motive = start_motive(seed=2)
    ours = connect_client(motive)
    theirs = natnet.NatNetClient(
        server_ip_address="127.0.0.1",
        local_ip_address="127.0.0.1",
        command_port=motive.command_port,
        data_port=motive.data_port,
        use_multicast=False,
    )
    their_frames: list = []
    theirs.on_data_frame_received_event.handlers.append(their_frames.append)
    descriptions: list = []
    theirs.on_data_description_received_event.handlers.append(descriptions.append)
    theirs.connect(timeout=2.0)
    try:
        theirs.request_modeldef()
        theirs.run_async()
        frames = {f.frame_number: f for f in _collect(ours, 0.6)}
    finally:
        theirs.shutdown()
    assert descriptions and sorted(rb.name for rb in descriptions[0].rigid_bodies) == ["sensor", "usb_plug"]
    common = [f for f in their_frames if f.prefix.frame_number in frames]
    assert len(common) >= 10
    ids = {rb.name: rb.id_num for rb in descriptions[0].rigid_bodies}
    for f in common:
        for name in ("sensor", "usb_plug"):
            rb = next(r for r in f.rigid_bodies if r.id_num == ids[name])
            assert rb.tracking_valid
            their_pose = geo.y_up_to_z_up(np.array([*rb.pos, *rb.rot]))
            np.testing.assert_allclose(their_pose, frames[f.prefix.frame_number].bodies[name].pose, atol=1e-6)


def test_multicast_on_loopback_ours_and_natnet_package(start_motive, connect_client) -> None:
    motive = start_motive(multicast=True, seed=4)
    ours = connect_client(motive)
    theirs = natnet.NatNetClient(
        server_ip_address="127.0.0.1",
        local_ip_address="127.0.0.1",
        multicast_address=motive.config.multicast_group,
        command_port=motive.command_port,
        data_port=motive.data_port,
        use_multicast=True,
    )
    their_frames: list = []
    theirs.on_data_frame_received_event.handlers.append(their_frames.append)
    theirs.connect(timeout=2.0)
    try:
        theirs.run_async()
        frames = {f.frame_number: f for f in _collect(ours, 0.5)}
    finally:
        theirs.shutdown()
    assert len(frames) >= 20
    common = [f for f in their_frames if f.prefix.frame_number in frames]
    assert len(common) >= 10
    f = common[-1]
    rb = next(r for r in f.rigid_bodies if r.id_num == 1)  # sensor has id 1 in the simulator
    np.testing.assert_allclose(
        geo.y_up_to_z_up(np.array([*rb.pos, *rb.rot])),
        frames[f.prefix.frame_number].bodies["sensor"].pose,
        atol=1e-6,
    )


def test_silent_or_absent_server_gives_device_not_found() -> None:
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))  # the port exists but nobody answers
    port = silent.getsockname()[1]
    try:
        client = NatNetClient("127.0.0.1", port, connect_timeout_s=0.3)
        with pytest.raises(DeviceNotFound, match=rf"127\.0\.0\.1:{port}.*unit-collect devices"):
            client.connect()
        assert not client.is_connected
        with pytest.raises(DeviceNotFound, match=rf"no NatNet server at 127\.0\.0\.1:{port}"):
            probe_natnet("127.0.0.1", port, timeout_s=0.3)
    finally:
        silent.close()


def test_unknown_rigid_body_lists_the_known_names(start_motive) -> None:
    motive = start_motive()
    client = NatNetClient(motive.host, motive.command_port, bodies=["sensor", "wrench"])
    with pytest.raises(UnknownRigidBody, match=r"'wrench'.*known rigid bodies: sensor, usb_plug"):
        client.connect()
    assert not client.is_connected


def test_tracking_dropouts_and_packet_loss_are_reported(start_motive, connect_client) -> None:
    motive = start_motive(
        rate_hz=240, dropout_prob=0.05, dropout_s=0.05, loss_prob=0.2, jitter_ms=4.0, seed=1
    )
    client = connect_client(motive)
    frames = _collect(client, 0.6)
    stats = client.stats()
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(numbers)
    assert stats.drops > 0 and motive.frames_lost > 0
    assert stats.software_latency_ms >= 1.0, "a uniform 0-4 ms send jitter shows in the software latency"
    invalid = [s for f in frames for s in f.bodies.values() if not s.valid]
    assert invalid, "drop-outs must show up as untracked samples"
    assert all(np.isnan(s.pose).all() for s in invalid)
    valid = [s for f in frames for s in f.bodies.values() if s.valid]
    assert valid and all(np.isfinite(s.pose).all() for s in valid)


def test_motive_restart_is_followed(start_motive, connect_client, caplog) -> None:
    first = start_motive(seed=1)
    client = connect_client(first, silence_s=0.3, keepalive_s=0.1)
    client.wait_frame(20.0)
    ports = {"command_port": first.command_port, "data_port": first.data_port}
    first.stop()
    assert until(lambda: client.stats().silent, 2.0), "a silent server must show in the stats"
    # Motive comes back on the same ports with new streaming ids and frame numbers from 1
    second = start_motive(seed=9, first_body_id=20, **ports)
    assert until(lambda: client.stats().reconnects >= 1 and not client.stats().silent, 4.0)
    after = client.wait_frame(20.0)
    # the new streaming ids (20, 21) were learnt from the new model definitions: the names still resolve
    assert set(after.bodies) == {"sensor", "usb_plug"} and after.bodies["sensor"].valid
    sensor, _ = second.scenario.world_poses(after.t_exposure)
    assert np.abs(after.bodies["sensor"].pose[:3] - sensor[:3]).max() < 1e-4
    assert "restarted or reconnected" in caplog.text


def test_malformed_packets_are_counted_and_the_stream_goes_on(start_motive, connect_client) -> None:
    motive = start_motive()
    client = connect_client(motive)
    client.wait_frame(20.0)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        good = motive.frame_packet(3)
        for bad in (b"\x07", b"\x07\x00\xff\xff" + b"x" * 20, good[:40], b"\x05\x00\x04\x00\xff\xff\xff\x7f"):
            attacker.sendto(bad, client.local_address)
        # model definitions (message 5) count only from the server's command port: that one is foreign
        assert until(lambda: (client.stats().malformed, client.stats().foreign) == (3, 1), 30.0)
    finally:
        attacker.close()
    # a listener that raises does not stop the stream either
    client.add_listener(lambda frame: 1 / 0)
    n = client.stats().frames
    assert until(lambda: client.stats().frames > n + 5, 2.0)
    assert client.is_connected


def test_server_forgets_clients_that_stop_keepaliving(start_motive, connect_client) -> None:
    motive = start_motive(client_timeout_s=0.3)
    client = connect_client(motive, keepalive_s=0.1)
    quiet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        quiet.bind(("127.0.0.1", 0))
        quiet.settimeout(1.0)
        quiet.sendto(nn.pack_request(nn.MessageId.CONNECT, "Ping"), (motive.host, motive.command_port))
        message_id, payload = nn.parse_header(quiet.recv(2048))
        assert message_id == nn.MessageId.SERVER_INFO
        assert nn.parse_server_info(payload).clock_frequency_hz == motive.config.clock_frequency_hz
        assert quiet.getsockname() in motive.clients
        assert nn.parse_header(quiet.recv(4096))[0] == nn.MessageId.FRAME_OF_DATA  # streamed to it
        assert until(lambda: quiet.getsockname() not in motive.clients, 2.0)
        assert client.local_address[1] in [port for _, port in motive.clients]  # ours keeps itself alive
    finally:
        quiet.close()


def test_probe_reports_the_server_info(start_motive) -> None:
    motive = start_motive(natnet_version=(4, 2), clock_frequency_hz=3_000_000)
    info = probe_natnet(motive.host, motive.command_port, timeout_s=1.0)
    assert info.version == (4, 2) and info.clock_frequency_hz == 3_000_000
    assert info.app_name == "Motive (simulated)"
    assert until(lambda: motive.clients == [], 1.0), "the probe says goodbye"


def test_open_mocap_specs() -> None:
    assert open_mocap("none") is None
    client = open_mocap("natnet://10.0.0.5:1600?multicast=1&up=z&local=10.0.0.2", bodies=["sensor"])
    assert isinstance(client, NatNetClient)
    assert (client.host, client.command_port, client.multicast, client.up_axis, client.local_ip) == (
        "10.0.0.5",
        1600,
        True,
        "z",
        "10.0.0.2",
    )
    assert open_mocap("natnet://motive.local").command_port == 1510
    with pytest.raises(ValueError, match=r"use one of: none, sim, natnet://HOST"):
        open_mocap("optitrack")
    with pytest.raises(ValueError, match="unknown option"):
        open_mocap("natnet://host?colour=red")
    with pytest.raises(MocapSpecError, match="names no host"):
        open_mocap("natnet://")
    for bad, why in [("99999", "out of range"), ("0", "out of range"), ("abc", "not a number")]:
        with pytest.raises(MocapSpecError, match=why):
            open_mocap(f"natnet://127.0.0.1:{bad}")


def test_an_unknown_host_name_is_said_to_be_unresolvable() -> None:
    client = open_mocap("natnet://nohost.invalid", connect_timeout_s=5.0)
    t0 = time.monotonic()
    with pytest.raises(DeviceNotFound, match=r"cannot resolve the host name 'nohost\.invalid'"):
        client.connect()
    assert time.monotonic() - t0 < 4.0  # said at once, not after the answer time-out
    assert not client.is_connected
    with pytest.raises(DeviceNotFound, match="cannot resolve the host name"):
        probe_natnet("nohost.invalid")


def test_wait_frame_times_out_when_frames_stop(start_motive, connect_client) -> None:
    from hardware.errors import ReadTimeout

    motive = start_motive()
    client = connect_client(motive)
    client.wait_frame(20.0)
    motive.stop()
    time.sleep(0.05)
    with pytest.raises(ReadTimeout, match=r"no NatNet frame from 127\.0\.0\.1"):
        client.wait_frame(0.3)
    assert client.stats().last_frame_age_s > 0.3


def test_frame_numbers_going_back_mean_a_restart() -> None:
    """A quick Motive restart (no silence): frame numbers reset, the model definitions are reloaded."""
    from hardware.natnet.sim_motive import SimMotive

    motive = SimMotive(SimMotiveConfig(command_port=0, data_port=0))
    client = NatNetClient(clock_warmup_frames=0)  # fed packets directly, as its receive thread would
    client.handle_packet(nn.pack_server_info(motive.server_info), time.time())
    client.handle_packet(nn.pack_model_defs(motive.model_defs, (4, 1)), time.time())
    for k in (100, 101, 103, 102):  # 102 arrives late: a reordered datagram is ignored, not a restart
        client.handle_packet(motive.frame_packet(k), time.time())
    assert client.stats().drops == 1 and client.latest.frame_number == 103
    client.handle_packet(motive.frame_packet(1), time.time())
    assert client.stats().reconnects == 1
    client.handle_packet(motive.frame_packet(2), time.time())  # no model definitions yet: held back
    assert client.latest.frame_number == 103
    client.handle_packet(nn.pack_model_defs(motive.model_defs, (4, 1)), time.time())
    client.handle_packet(motive.frame_packet(3), time.time())
    assert client.latest.frame_number == 3 and client.stats().frames == 4


def test_host_clock_jump_restarts_the_estimate(caplog) -> None:
    """NTP steps this host's clock 5 s forward mid-stream: pose times follow once the jump is confirmed
    (a second of packets all late by it)."""
    from hardware.natnet.sim_motive import SimMotive

    motive = SimMotive(SimMotiveConfig(command_port=0, data_port=0))
    client = NatNetClient(clock_warmup_frames=0)
    t0 = time.time()
    client.handle_packet(nn.pack_server_info(motive.server_info), t0)
    client.handle_packet(nn.pack_model_defs(motive.model_defs, (4, 1)), t0)
    latency = 0.0035  # mid-exposure to arrival
    for k in range(1, 181):  # 1.5 s at 120 Hz, the host clock 5 s ahead after the first 20 frames
        jump = 5.0 if k > 20 else 0.0
        client.handle_packet(motive.frame_packet(k), motive.exposure_time(k) + latency + jump)
    assert client.stats().clock_resets == 1 and "clock jump" in caplog.text
    last = client.latest
    assert abs(last.t_exposure - (motive.exposure_time(180) + 5.0)) < 2e-3


def test_specs_are_case_insensitive_and_refuse_ipv6_and_bad_options() -> None:
    from hardware.mocap import natnet_client

    client = open_mocap("NATNET://10.0.0.5:1600?multicast=1&local=10.0.0.2", bodies=["sensor"])
    assert (client.host, client.command_port, client.multicast, client.local_ip) == (
        "10.0.0.5",
        1600,
        True,
        "10.0.0.2",
    )
    assert open_mocap(" None ") is None
    assert natnet_client("10.0.0.5?up=z").up_axis == "z"  # `devices --natnet` form, no scheme
    for spec, why in [
        ("natnet://[::1]:1510", "IPv6"),
        ("natnet://10.0.0.5?local=eth0", "not an IPv4 address"),
        ("natnet://10.0.0.5?multicast=maybe", "multicast must be 1 or 0"),
    ]:
        with pytest.raises(MocapSpecError, match=why):
            open_mocap(spec)
    with pytest.raises(DeviceNotFound, match="IPv6"):
        probe_natnet("::1")


def test_packets_are_stamped_when_they_arrive_not_when_they_are_read() -> None:
    """A receive thread that runs late (a stalled process) still knows when each datagram came: the
    kernel's stamp, so neither the clock estimate nor t_received shift by the stall."""
    from hardware.natnet.client import _STAMP_SPACE, arrival_time, stamp_arrivals

    rx, tx = (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM),
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM),
    )
    try:
        rx.bind(("127.0.0.1", 0))
        stamp_arrivals(rx)
        sent = time.time()
        tx.sendto(b"x", rx.getsockname())
        time.sleep(0.5)  # the reader is late
        _, ancillary, _, _ = rx.recvmsg(64, _STAMP_SPACE)
        read = time.time()
        stamp = arrival_time(ancillary)
    finally:
        rx.close()
        tx.close()
    assert sent - 0.01 <= stamp < read - 0.4, "the arrival time, half a second before the read"


def test_the_receive_thread_alone_asks_for_the_device_priority(device_priority: int) -> None:
    """hardware.priority: the NatNet receiver reads frames before the rest of its process runs (at
    the default device niceness where the system allows it); the process around it keeps its niceness."""
    own, expected = os.getpriority(os.PRIO_PROCESS, 0), device_priority
    with open_mocap("sim", sim=SimMotiveConfig(seed=1), bodies=["sensor", "usb_plug"]) as mocap:
        assert until(lambda: mocap.stats().frames > 0, 30.0)
        (tid,) = [t.native_id for t in threading.enumerate() if t.name == "natnet-receive"]
        assert os.getpriority(os.PRIO_PROCESS, tid) == expected
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == own
