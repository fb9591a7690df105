"""OptiTrack NatNet: our own protocol parser, a client for Motive, and a simulated Motive.

- :mod:`hardware.natnet.protocol`: message ids, typed messages, ``pack_*``/``parse_*`` (NatNet 3.0-4.2).
- :class:`NatNetClient`: a :class:`hardware.mocap.MocapSource` for Motive (unicast or multicast).
- :class:`SimMotive` / :func:`run_sim_motive`: a NatNet 4.1 server streaming the simulated truth.
- :func:`probe_natnet`: ask a server for its server info (``unit-collect devices``).
- :func:`bench_parse`: frames parsed per second (``unit-collect bench capture``).

See docs/mocap.md.
"""

from __future__ import annotations

from hardware.natnet.bench import bench_parse
from hardware.natnet.client import NatNetClient, probe_natnet
from hardware.natnet.protocol import MalformedPacket, ServerInfo
from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig, run_sim_motive

__all__ = [
    "MalformedPacket",
    "NatNetClient",
    "ServerInfo",
    "SimMotive",
    "SimMotiveConfig",
    "bench_parse",
    "probe_natnet",
    "run_sim_motive",
]
