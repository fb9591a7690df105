"""Benchmark: NatNet frames parsed per second (``unit-collect bench capture``, docs/benchmarks.md)."""

from __future__ import annotations

import struct
import time

from hardware.natnet import protocol as nn


def _rate(fn, n: int) -> float:
    fn()  # warm up
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)


def bench_parse(n: int = 20_000) -> dict:
    """Parse the same simulated NatNet 4.1 frame ``n`` times with each parser; frames per second.

    The frame is what the simulated Motive streams: two rigid bodies, their marker sets (4 markers
    each) and 8 labeled markers. Keys: ``packet_bytes``, ``ours_frames_per_s`` (:func:`parse_frame`),
    ``client_frames_per_s`` (the client's whole per-packet path: parse, Y-up to Z-up, clock
    conversion, :class:`~hardware.mocap.MocapFrame`), ``natnet_pkg_frames_per_s`` (the PyPI
    ``natnet`` 0.3.0 parser on the same bytes; ``None`` with ``natnet_pkg_error`` if unavailable).
    """
    from hardware.natnet.client import NatNetClient
    from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig

    motive = SimMotive(SimMotiveConfig(command_port=0, data_port=0, natnet_version=(4, 1)))
    packet = motive.frame_packet(1)
    version = motive.config.natnet_version
    _, payload = nn.parse_header(packet)
    result: dict = {"n": n, "natnet_version": "{}.{}".format(*version), "packet_bytes": len(packet)}
    result["ours_frames_per_s"] = _rate(lambda: nn.parse_frame(payload, version), n)

    client = NatNetClient()  # never connected: fed the server's packets directly
    client.handle_packet(nn.pack_server_info(motive.server_info), time.time())
    client.handle_packet(nn.pack_model_defs(motive.model_defs, version), time.time())
    # Fresh frame numbers and transmit ticks for each packet, as a live stream has.
    live = bytearray(packet)
    state = {"k": 1}

    def client_step() -> None:
        state["k"] += 1
        struct.pack_into("<i", live, 4, state["k"])
        struct.pack_into("<Q", live, len(live) - 18, motive.ticks(time.monotonic()))
        client.handle_packet(bytes(live), time.time())

    result["client_frames_per_s"] = _rate(client_step, n)

    try:
        from natnet import DataFrame, PacketBuffer, Version

        def theirs() -> None:
            buf = PacketBuffer(packet)
            buf.pointer = 4  # after the header, as their client reads it
            DataFrame.read_from_buffer(buf, Version(*version))

        result["natnet_pkg_frames_per_s"] = _rate(theirs, n)
    except Exception as exc:  # the optional dependency may be missing or fail on these bytes
        result["natnet_pkg_frames_per_s"] = None
        result["natnet_pkg_error"] = repr(exc)
    return result
