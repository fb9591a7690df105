"""The motion-capture contract: what the recorder gets from any mocap source.

``open_mocap("none" | "sim" | "natnet://HOST[:PORT][?multicast=1&up=y|z&local=IP]")`` returns a
:class:`MocapSource` (``None`` for ``"none"``). Once connected it calls each listener, on its receive
thread, with a :class:`MocapFrame` per mocap frame: rigid body poses by NAME in this project's Z-up
world (metres, ``xyzw`` quaternions), ``t_exposure`` already converted to this host's clock (when the
cameras saw the markers), and ``t_received`` (when the packet arrived).
"""

from __future__ import annotations

import abc
import contextlib
import ipaddress
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from hardware.natnet.client import NatNetClient
    from hardware.natnet.sim_motive import SimMotiveConfig
    from hardware.sim.scenario import Scenario


class MocapSpecError(ValueError):
    """A mocap spec or address that cannot name a source (bad port, no host, unknown option)."""


@dataclass(frozen=True, slots=True)
class RigidBodySample:
    """One rigid body in one frame: ``pose`` (7,) float64 ``T_world_body``, Z up; NaN when untracked."""

    pose: np.ndarray
    valid: bool


@dataclass(frozen=True)
class MocapFrame:
    """One mocap frame. Times are host epoch seconds."""

    frame_number: int
    t_exposure: float  # camera mid-exposure on this host's clock
    t_received: float  # when the packet arrived here
    bodies: dict[str, RigidBodySample] = field(default_factory=dict)
    server_timestamp: float = 0.0  # Motive's own frame timestamp (s since it started streaming)
    precision_timestamp: float | None = None  # NatNet 4.1 eSync/PTP time (s), None without such a source


class MocapStats(BaseModel):
    """Per-stream statistics (the health line and ``unit-collect devices`` show these)."""

    model_config = ConfigDict(frozen=True)

    source: str = Field(description="what is streamed, e.g. natnet://127.0.0.1:1510")
    connected: bool
    rate_hz: float = Field(0.0, description="frames received per second over the last second")
    frames: int = Field(0, description="frames received since connect")
    drops: int = Field(0, description="frames missing from the frame-number sequence")
    malformed: int = Field(0, description="packets that could not be parsed (dropped and logged)")
    foreign: int = Field(0, description="packets from other addresses than the server's (dropped)")
    requeries: int = Field(0, description="server info asked again after a run of unparseable frames")
    software_latency_ms: float | None = Field(None, description="Motive transmit minus data received")
    system_latency_ms: float | None = Field(None, description="Motive transmit minus mid-exposure")
    last_frame_age_s: float | None = Field(None, description="host seconds since the last frame arrived")
    silent: bool = Field(False, description="no packet from the server for the silence time-out")
    tracking: dict[str, bool] = Field(default_factory=dict, description="tracking-valid per rigid body")
    clock_offset_s: float | None = Field(None, description="host epoch minus server clock, seconds")
    clock_resets: int = Field(0, description="clock jumps detected")
    reconnects: int = Field(0, description="server restarts / reconnections handled")
    natnet_version: str | None = None
    server: str | None = Field(None, description="server application name and version")


Listener = Callable[[MocapFrame], None]


class MocapSource(abc.ABC):
    """A stream of rigid body poses. Use as a context manager: ``with open_mocap(spec) as mocap:``."""

    def __init__(self) -> None:
        self._listeners: list[Listener] = []
        self._listeners_lock = threading.Lock()

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the stream; raises ``DeviceNotFound``/``ReadTimeout`` with a message that says what to do."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Close the stream (safe to call twice)."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """Whether the stream is open."""

    @property
    @abc.abstractmethod
    def rigid_bodies(self) -> list[str]:
        """Names of the rigid bodies the source knows."""

    @abc.abstractmethod
    def stats(self) -> MocapStats:
        """Statistics of the stream so far."""

    @abc.abstractmethod
    def wait_frame(self, timeout_s: float = 1.0) -> MocapFrame:
        """The next frame to arrive; raises ``ReadTimeout`` when none comes within ``timeout_s``."""

    @property
    @abc.abstractmethod
    def latest(self) -> MocapFrame | None:
        """The newest frame received, or ``None``."""

    def add_listener(self, fn: Listener) -> None:
        """Call ``fn(frame)`` on the receive thread for every frame; keep it short, never block."""
        with self._listeners_lock:
            self._listeners.append(fn)

    def remove_listener(self, fn: Listener) -> None:
        """Stop calling ``fn`` (no error if it was not registered)."""
        with self._listeners_lock, contextlib.suppress(ValueError):
            self._listeners.remove(fn)

    def _listeners_snapshot(self) -> tuple[Listener, ...]:
        with self._listeners_lock:
            return tuple(self._listeners)

    def __enter__(self) -> MocapSource:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()


def open_mocap(
    spec: str,
    *,
    bodies: list[str] | None = None,
    sim: SimMotiveConfig | None = None,
    scenario: Scenario | None = None,
    connect_timeout_s: float = 2.0,
) -> MocapSource | None:
    """The mocap source named by ``spec`` (not yet connected), or ``None`` for ``"none"``.

    - ``"natnet://HOST[:PORT]"``: a Motive server (command port 1510 by default). Query options:
      ``multicast=1`` (default unicast), ``up=y`` (Motive's default; ``z`` if Motive streams Z up),
      ``local=IP`` (this host's interface for multicast).
    - ``"sim"``: a simulated Motive on loopback (ephemeral ports) configured by ``sim``, started and
      stopped with the returned client, which talks to it over real UDP. Pass the ``scenario`` that
      the simulated sensor follows so both share one truth (else one is built from ``sim``).

    ``bodies`` are rigid body names that must exist: ``connect`` raises ``UnknownRigidBody`` if not.
    """
    from hardware.natnet.client import NatNetClient

    kind = spec.strip().lower()
    if kind == "none":
        return None
    if kind == "sim":
        from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig

        config = (sim or SimMotiveConfig()).model_copy(update={"command_port": 0, "data_port": 0})
        server = SimMotive(config, scenario=scenario)
        return NatNetClient.for_server(server, bodies=bodies, connect_timeout_s=connect_timeout_s)
    if kind.startswith("natnet://"):
        return natnet_client(spec, bodies=bodies, connect_timeout_s=connect_timeout_s)
    raise MocapSpecError(f"unknown mocap spec {spec!r}: use none, sim or natnet://HOST[:PORT]")


def natnet_client(spec: str, **kwargs: Any) -> NatNetClient:
    """A (not yet connected) client for ``natnet://HOST[:PORT][?multicast=1&up=y|z&local=IP]`` (or the
    same without ``natnet://``), with every option of the spec applied: ``record``'s ``--mocap`` and
    ``devices --natnet`` both come here. ``kwargs`` go to :class:`NatNetClient` (``bodies=``, ...)."""
    from hardware.natnet.client import NatNetClient

    host, port, query = parse_natnet_spec(spec)
    up = query.get("up", "y").lower()
    if up not in ("y", "z"):
        raise MocapSpecError(f"mocap spec {spec!r}: up must be y or z, got {up!r}")
    multicast = query.get("multicast", "0").lower()
    if multicast not in _FLAGS:
        raise MocapSpecError(f"mocap spec {spec!r}: multicast must be 1 or 0, got {multicast!r}")
    return NatNetClient(
        host,
        port,
        multicast=_FLAGS[multicast],
        local_ip=query.get("local", "0.0.0.0"),
        up_axis=up,  # type: ignore[arg-type]  (checked above)
        **kwargs,
    )


_FLAGS = {
    "1": True,
    "true": True,
    "yes": True,
    "on": True,
    "0": False,
    "false": False,
    "no": False,
    "off": False,
}


def check_port(port: int | str, where: str) -> int:
    """``port`` as an int in 1-65535, else ``MocapSpecError`` naming ``where`` (the spec or option)."""
    try:
        value = int(port)
    except (TypeError, ValueError):
        raise MocapSpecError(f"{where}: port {port!r} is not a number (use 1-65535)") from None
    if not 1 <= value <= 65535:
        raise MocapSpecError(f"{where}: port {value} is out of range (use 1-65535)")
    return value


def parse_natnet_spec(spec: str) -> tuple[str, int, dict[str, str]]:
    """``natnet://HOST[:PORT][?opt=v&...]`` (or plain ``HOST[:PORT]``) -> ``(host, port, options)``.

    The port defaults to Motive's command port 1510; options are checked against the known ones
    (``multicast``, ``up``, ``local``). Raises ``MocapSpecError`` saying what is wrong.
    """
    from hardware.natnet.protocol import DEFAULT_COMMAND_PORT

    text = spec.strip()
    url = urlsplit(text if "://" in text else "natnet://" + text)  # the scheme comes out lower case
    if url.scheme != "natnet":
        raise MocapSpecError(f"mocap spec {spec!r}: use natnet://HOST[:PORT]")
    if not url.hostname:
        raise MocapSpecError(f"mocap spec {spec!r} names no host; use natnet://HOST[:PORT]")
    if ":" in url.hostname:
        raise MocapSpecError(
            f"mocap spec {spec!r}: {url.hostname} is an IPv6 address, which NatNet does not support (Motive "
            "streams over IPv4): give Motive's IPv4 address or host name"
        )
    local = {k: v[-1] for k, v in parse_qs(url.query).items()}.get("local")
    if local is not None:
        try:
            ipaddress.IPv4Address(local)
        except ValueError:
            raise MocapSpecError(
                f"mocap spec {spec!r}: local={local!r} is not an IPv4 address (give this host's interface "
                "address facing Motive)"
            ) from None
    # The port as typed (urlsplit's .port rejects bad ones with a message that names no spec).
    after_host = url.netloc.rpartition("]")[2] if url.netloc.startswith("[") else url.netloc
    _, colon, port_text = after_host.rpartition(":")
    port = check_port(port_text, f"mocap spec {spec!r}") if colon else DEFAULT_COMMAND_PORT
    query = {k: v[-1] for k, v in parse_qs(url.query).items()}
    unknown = set(query) - {"multicast", "up", "local"}
    if unknown:
        raise MocapSpecError(
            f"mocap spec {spec!r}: unknown option(s) {sorted(unknown)}; known: multicast, up, local"
        )
    return url.hostname, port, query


__all__ = [
    "Listener",
    "MocapFrame",
    "MocapSource",
    "MocapSpecError",
    "MocapStats",
    "RigidBodySample",
    "check_port",
    "natnet_client",
    "open_mocap",
    "parse_natnet_spec",
]
