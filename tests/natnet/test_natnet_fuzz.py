"""Fuzzing the parser: whatever the bytes, it returns a message or raises our MalformedPacket only."""

from __future__ import annotations

import contextlib
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hardware.natnet import protocol as nn
from hardware.natnet.client import NatNetClient
from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)]
FUZZ = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _valid_packets() -> list[tuple[tuple[int, int], bytes]]:
    """Real packets of every kind the simulated Motive sends, for every version."""
    out = []
    for version in VERSIONS:
        motive = SimMotive(SimMotiveConfig(command_port=0, data_port=0, natnet_version=version, seed=3))
        out += [
            (version, motive.frame_packet(5)),
            (version, nn.pack_model_defs(motive.model_defs, version)),
            (version, nn.pack_server_info(motive.server_info)),
        ]
    return out


PACKETS = _valid_packets()


def _parse_everything(packet: bytes, version: tuple[int, int]) -> None:
    """Run every parser on the payload; only MalformedPacket may come out."""
    try:
        _, payload = nn.parse_header(packet)
    except nn.MalformedPacket:
        return
    for parse in (
        lambda p: nn.parse_frame(p, version),
        lambda p: nn.parse_model_defs(p, version),
        nn.parse_server_info,
        nn.parse_request,
    ):
        with contextlib.suppress(nn.MalformedPacket):
            parse(payload)


@FUZZ
@given(data=st.binary(max_size=600), version=st.sampled_from(VERSIONS))
def test_random_bytes_only_raise_malformed(data: bytes, version: tuple[int, int]) -> None:
    _parse_everything(data, version)


@FUZZ
@given(data=st.binary(max_size=400), message_id=st.sampled_from(list(nn.MessageId)))
def test_random_payload_with_a_valid_header(data: bytes, message_id: int) -> None:
    _parse_everything(nn.pack_message(message_id, data), (4, 1))


@FUZZ
@given(which=st.integers(0, len(PACKETS) - 1), cut=st.integers(0, 10_000))
def test_truncated_valid_packets(which: int, cut: int) -> None:
    version, packet = PACKETS[which]
    cut %= len(packet)
    _parse_everything(packet[:cut], version)
    # a truncated payload behind a header that matches its length: the body parser must notice
    _, payload = nn.parse_header(packet)
    with pytest.raises(nn.MalformedPacket):
        if packet[0] == nn.MessageId.FRAME_OF_DATA:
            nn.parse_frame(payload[: cut % len(payload)], version)
        elif packet[0] == nn.MessageId.MODEL_DEF:
            nn.parse_model_defs(payload[: cut % len(payload)], version)
        else:
            nn.parse_server_info(payload[: cut % len(payload)])


@FUZZ
@given(
    which=st.integers(0, len(PACKETS) - 1),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 7)), min_size=1, max_size=8),
)
def test_bit_flips_of_valid_packets(which: int, flips: list[tuple[int, int]]) -> None:
    version, packet = PACKETS[which]
    data = bytearray(packet)
    for pos, bit in flips:
        data[pos % len(data)] ^= 1 << bit
    _parse_everything(bytes(data), version)


@FUZZ
@given(data=st.binary(max_size=300), which=st.integers(0, len(PACKETS) - 1), flip=st.integers(0, 10_000))
def test_client_packet_handler_never_raises(data: bytes, which: int, flip: int) -> None:
    """The receive loop's handler counts bad packets and keeps going."""
    client = NatNetClient()
    version = (4, 1)
    motive = SimMotive(SimMotiveConfig(command_port=0, data_port=0, natnet_version=version))
    client.handle_packet(nn.pack_server_info(motive.server_info), time.time())
    client.handle_packet(nn.pack_model_defs(motive.model_defs, version), time.time())
    _, packet = PACKETS[which]
    flipped = bytearray(packet)
    flipped[flip % len(flipped)] ^= 0x5A
    for bad in (data, bytes(flipped), packet[: flip % len(packet)]):
        client.handle_packet(bad, time.time())  # must not raise
    assert client.stats().malformed <= 3
    client.handle_packet(b"\x07\x00", time.time())  # a header cut short is always malformed
    assert client.stats().malformed >= 1
