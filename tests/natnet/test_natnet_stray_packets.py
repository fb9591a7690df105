"""Stray and spoofed NatNet packets over real UDP on loopback: the stream survives them."""

from __future__ import annotations

import socket
import time

import pytest
from natnet_helpers import until

from hardware.natnet import protocol as nn


def _stray_info(version: tuple[int, int], clock_hz: int) -> bytes:
    """A server info as another NatNet server (or a replayed capture) on the network would send it."""
    info = nn.ServerInfo("junk", (1, 0, 0, 0), (*version, 0, 0), clock_hz, 1511, False, "239.255.42.99")
    return nn.pack_server_info(info)


@pytest.mark.parametrize(
    ("version", "clock_hz"), [((3, 0), 10_000_000), ((4, 1), 1000)], ids=["v3.0", "1kHz"]
)
def test_a_server_info_from_another_port_is_ignored(start_motive, connect_client, version, clock_hz) -> None:
    motive = start_motive()
    client = connect_client(motive)
    client.wait_frame(20.0)
    offset = client.stats().clock_offset_s
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        stray.sendto(_stray_info(version, clock_hz), client.local_address)
        assert until(lambda: client.stats().foreign == 1, 2.0)
    finally:
        stray.close()
    n = client.stats().frames
    assert until(lambda: client.stats().frames > n + 30, 3.0), "the stream must go on"
    st = client.stats()
    assert (st.natnet_version, st.reconnects, st.malformed) == ("4.1", 0, 0)
    assert st.server == "Motive (simulated) 3.1.0.0" and abs(st.clock_offset_s - offset) < 0.01


@pytest.mark.parametrize("multicast", [False, True], ids=["unicast", "multicast"])
def test_frames_from_another_address_are_dropped(start_motive, connect_client, multicast: bool) -> None:
    """A frame numbered far ahead from 127.0.0.2 would make every real frame look like a restart."""
    motive = start_motive(multicast=multicast)
    # A loaded host can stall the simulated Motive for a second, which is a genuine silence; only the
    # strays are under test here.
    client = connect_client(motive, silence_s=30.0)
    client.wait_frame(20.0)
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        stray.bind(("127.0.0.2", 0))
        target = (motive.config.multicast_group, motive.data_port) if multicast else client.local_address
        if multicast:
            stray.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.2"))
            stray.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        for k in range(3):
            stray.sendto(motive.frame_packet(10**7 + k), target)
        assert until(lambda: client.stats().foreign >= 3, 2.0)
    finally:
        stray.close()
    n = client.stats().frames
    assert until(lambda: client.stats().frames > n + 30, 30.0)
    assert client.latest.frame_number < 10**7 and client.stats().reconnects == 0


def test_a_run_of_unparseable_frames_asks_for_the_server_info_again(
    start_motive, connect_client, caplog
) -> None:
    """A wrong server info that does come from the server's address (spoofed; or Motive reconfigured
    between two answers): 4.1 frames read as 3.0 do not parse. After a run of them the client asks the
    server again, gets the real server info and streams on; stats show it."""
    motive = start_motive()
    client = connect_client(motive)
    client.wait_frame(20.0)
    server = (motive.host, motive.command_port)
    client.handle_packet(_stray_info((3, 0), 10_000_000), time.time(), source=server)
    assert client.stats().natnet_version == "3.0"
    assert until(lambda: client.stats().requeries >= 1, 3.0), "a run of malformed frames re-queries"
    assert until(lambda: client.stats().natnet_version == "4.1", 10.0)
    n = client.stats().frames
    assert until(lambda: client.stats().frames > n + 30, 10.0)
    st = client.stats()
    assert st.malformed >= 10 and st.reconnects >= 1
    assert "asking for the server info again" in caplog.text


def test_an_answer_from_another_port_is_named_when_the_connect_fails() -> None:
    """A server info from a port we did not ask is not taken, but the time-out message names it."""
    import threading

    from hardware.errors import DeviceNotFound
    from hardware.natnet.client import NatNetClient

    asked, other = (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM),
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM),
    )
    asked.bind(("127.0.0.1", 0))
    other.bind(("127.0.0.1", 0))
    asked.settimeout(2.0)

    def answer_from_elsewhere() -> None:
        _, client_address = asked.recvfrom(2048)
        other.sendto(_stray_info((4, 1), 10_000_000), client_address)

    thread = threading.Thread(target=answer_from_elsewhere, daemon=True)
    thread.start()
    client = NatNetClient("127.0.0.1", asked.getsockname()[1], connect_timeout_s=0.8)
    try:
        with pytest.raises(
            DeviceNotFound, match=rf"a NatNet answer came from 127\.0\.0\.1:{other.getsockname()[1]}"
        ):
            client.connect()
        assert client.stats().foreign == 1
    finally:
        thread.join(3.0)
        asked.close()
        other.close()


def test_old_frames_replayed_from_the_servers_address_never_silence_the_stream(
    start_motive, connect_client, caplog
) -> None:
    """Genuine frames recorded earlier, replayed at 60/s from the server's own IP but another port,
    while the real stream runs: no restart is believed, the stream never looks silent, each replayed
    frame is counted foreign and the log names the replay's real sender."""
    motive = start_motive()
    client = connect_client(motive, silence_s=30.0)  # a loaded host's own stalls are not under test
    client.wait_frame(20.0)
    n0, restarts0 = client.stats().frames, client.stats().reconnects
    replay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent_seen = []
    try:
        replay.bind((motive.host, 0))  # the server's address, another port
        port = replay.getsockname()[1]
        old = [motive.frame_packet(k) for k in range(1, 41)]  # frame numbers far behind the live ones
        t_end = time.monotonic() + 1.5
        k = 0
        while time.monotonic() < t_end:
            replay.sendto(old[k % len(old)], client.local_address)
            k += 1
            silent_seen.append(client.stats().silent)
            time.sleep(1 / 60)
        sent = k
        assert until(lambda: client.stats().foreign >= sent * 0.9, 2.0)
    finally:
        replay.close()
    st = client.stats()
    assert st.reconnects == restarts0, "a replay from another port is no evidence of a restart"
    assert not any(silent_seen) and not st.silent
    assert st.frames - n0 > 60, "the live stream went on (120 Hz over 1.5 s)"
    assert client.latest.frame_number > 40  # a live frame, not one of the replayed 1-40
    assert f"from {motive.host}:{port}" in caplog.text
    assert "restarted" not in caplog.text


def test_a_sustained_run_from_a_new_port_is_followed_once_the_stream_stops(
    start_motive, connect_client
) -> None:
    """Motive's data socket moving (a restart that keeps the address) is believed from a run of
    consecutive frames, but only while the known stream is silent."""
    motive = start_motive()
    client = connect_client(motive, silence_s=0.3)
    client.wait_frame(20.0)
    packets = [motive.frame_packet(k) for k in range(10**6, 10**6 + 200)]
    motive.stop()  # the known stream falls silent
    assert until(lambda: client.stats().silent, 2.0)
    mover = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        mover.bind((motive.host, 0))
        for packet in packets:
            mover.sendto(packet, client.local_address)
            time.sleep(1 / 240)
        assert until(lambda: client.latest.frame_number >= 10**6 + 100, 2.0), "the new port was followed"
    finally:
        mover.close()
    assert client.stats().foreign >= 20  # the first frames of the run were held back


def test_a_malformed_packet_from_a_stray_sender_is_logged_with_that_sender(
    start_motive, connect_client, caplog
) -> None:
    motive = start_motive()
    client = connect_client(motive)
    client.wait_frame(20.0)
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        stray.bind((motive.host, 0))
        stray.sendto(b"\x07\x00\xff\xff" + b"x" * 20, client.local_address)  # truncated: a bad header
        assert until(lambda: client.stats().malformed >= 1, 2.0)
        port = stray.getsockname()[1]
    finally:
        stray.close()
    assert f"malformed NatNet packet from {motive.host}:{port}" in caplog.text
