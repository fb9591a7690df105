"""Fixtures for the NatNet tests: simulated Motive servers on loopback with ephemeral ports."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from hardware.natnet.client import NatNetClient
from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig


@pytest.fixture
def start_motive() -> Iterator[Callable[..., SimMotive]]:
    """``start_motive(**config fields)`` -> a running SimMotive on 127.0.0.1, stopped after the test."""
    started: list[SimMotive] = []

    def start(**fields: object) -> SimMotive:
        fields = {"command_port": 0, "data_port": 0, **fields}
        motive = SimMotive(SimMotiveConfig(**fields)).start()  # type: ignore[arg-type]
        started.append(motive)
        return motive

    yield start
    for motive in started:
        motive.stop()


@pytest.fixture
def connect_client() -> Iterator[Callable[..., NatNetClient]]:
    """``connect_client(motive, **client options)`` -> a connected NatNetClient, closed after the test."""
    clients: list[NatNetClient] = []

    def connect(motive: SimMotive, **options: object) -> NatNetClient:
        options.setdefault("multicast", motive.config.multicast)
        if motive.config.multicast:
            options.setdefault("local_ip", "127.0.0.1")
        client = NatNetClient(motive.host, motive.command_port, **options)  # type: ignore[arg-type]
        clients.append(client)
        client.connect()
        return client

    yield connect
    for client in clients:
        client.disconnect()
