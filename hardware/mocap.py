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
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hardware.errors import MocapSpecError
from hardware.registry import MOCAP, resolve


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


def open_mocap(spec: str, **options: Any) -> MocapSource | None:
    """The mocap source named by ``spec`` (not yet connected), or ``None`` for ``"none"``, from the backend
    registry (:data:`hardware.registry.MOCAP`).

    - ``"natnet://HOST[:PORT]"``: a Motive server (command port 1510 by default). Query options:
      ``multicast=1`` (default unicast), ``up=y`` (Motive's default; ``z`` if Motive streams Z up),
      ``local=IP`` (this host's interface for multicast).
    - ``"sim"``: a simulated Motive on loopback (ephemeral ports) configured by ``sim=SimMotiveConfig``,
      started and stopped with the returned client, which talks to it over real UDP. Pass the
      ``scenario=`` that the simulated sensor follows so both share one truth.

    ``bodies=`` names rigid bodies that must exist (``connect`` raises ``UnknownRigidBody`` if not);
    ``connect_timeout_s=`` bounds the handshake. Raises ``MocapSpecError`` naming the forms.
    """
    source = MOCAP.open(spec, **options)
    if source is not None and not isinstance(source, MocapSource):
        raise TypeError(f"the {spec!r} backend made a {type(source).__name__}, not a MocapSource")
    return source


# Old spellings: NatNet's own address parsing lives in hardware.natnet.spec now (the contract knows no
# backend); these reach it through the registry's resolver, so the contract still imports none.
def natnet_client(spec: str, **kwargs: Any) -> MocapSource:
    """A (not yet connected) NatNet client for ``natnet://HOST[:PORT][?...]`` or ``HOST[:PORT][?...]``
    (``record --mocap`` and ``devices --natnet``); see :func:`hardware.natnet.backend.open_natnet`."""
    return MOCAP.open_as("natnet", spec, **kwargs)


def parse_natnet_spec(spec: str) -> tuple[str, int, dict[str, str]]:
    """See :func:`hardware.natnet.spec.parse_natnet_spec`."""
    return resolve("hardware.natnet.spec:parse_natnet_spec")(spec)


def check_port(port: int | str, where: str) -> int:
    """See :func:`hardware.natnet.spec.check_port`."""
    return resolve("hardware.natnet.spec:check_port")(port, where)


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
