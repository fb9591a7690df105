"""NatNet client for Motive (NatNet 3.0 to 4.2, unicast or multicast), as a :class:`MocapSource`.

Connecting sends a connect request to Motive's command port and waits for the server info (NatNet
version, clock frequency, multicast settings), then requests the model definitions and maps rigid body
names to streaming ids. One receive thread then reads every packet, parses it with
:mod:`hardware.natnet.protocol`, converts poses to the Z-up world and the camera mid-exposure ticks to
this host's clock (:mod:`hardware.natnet.clock`) and calls the listeners.

The receive thread never dies of bad input: malformed packets are counted and logged (at most one log
line per 5 s), a failing listener is logged. Packets count only from the server: server info and model
definitions from the command port we talk to, frames from the server's address; others are dropped and
counted (``stats().foreign``), so a stray server info cannot replace the real one. A run of frames that
do not parse makes the client ask for the server info again (``stats().requeries``). In unicast it
keeps the stream alive with keep-alives.
When the server falls silent it keeps asking for a connection; when Motive restarts (a new server
info, frame numbers going back, or the "models changed" flag) it fetches the model definitions again,
restarts the clock estimate and logs it.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import select
import socket
import struct
import sys
import threading
import time
from typing import TYPE_CHECKING, Literal

import numpy as np

from hardware.errors import DeviceNotFound, ReadTimeout, UnknownRigidBody
from hardware.mocap import MocapFrame, MocapSource, MocapStats, RigidBodySample
from hardware.natnet import protocol as nn
from hardware.natnet.clock import ClockSync
from hardware.natnet.spec import check_port
from hardware.priority import raise_thread_priority
from unit_collect.core.geometry import y_up_to_z_up

if TYPE_CHECKING:
    from hardware.natnet.sim_motive import SimMotive

logger = logging.getLogger(__name__)

_HINT = "run `unit-collect devices` to test the connection"
_REORDER_WINDOW = 8  # a frame this many numbers behind the newest is a reordered packet, not a restart
# This many frames in a row that do not parse (and no good one between) mean our idea of the server
# (its NatNet version) is wrong, not that the network flipped bits: ask for the server info again.
_MALFORMED_RUN = 10
_REQUERY_INTERVAL_S = 1.0
# Frames from the server's address but another port than its data port (or the command port) are
# believed only as a run this long, consecutive, while the known stream is silent: Motive's data socket
# moved (a restart). Replayed or forged frames beside a live stream never get in.
_ADOPT_RUN = 24
_MAX_RUNS = 16  # other ports tracked at once
# Messages that only the server's command port sends; anything else from elsewhere is a stray packet.
_COMMAND_MESSAGES = frozenset(
    {
        nn.MessageId.SERVER_INFO,
        nn.MessageId.MODEL_DEF,
        nn.MessageId.MESSAGE_STRING,
        nn.MessageId.UNRECOGNIZED_REQUEST,
    }
)
_NAN_POSE = np.full(7, np.nan)


class _RateLimitedLog:
    """Log at most once per ``interval_s``, saying how many messages were held back."""

    def __init__(self, interval_s: float = 5.0) -> None:
        self.interval_s = interval_s
        self._last = -np.inf
        self._held = 0

    def warning(self, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last < self.interval_s:
            self._held += 1
            return
        suffix = f" ({self._held} similar messages held back)" if self._held else ""
        logger.warning(msg + suffix, *args)
        self._last, self._held = now, 0


class NatNetClient(MocapSource):
    """A Motive stream. ``with NatNetClient("192.168.1.10") as mocap: mocap.wait_frame()``."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        command_port: int = nn.DEFAULT_COMMAND_PORT,
        *,
        multicast: bool = False,
        local_ip: str = "0.0.0.0",
        up_axis: Literal["y", "z"] = "y",
        bodies: list[str] | None = None,
        connect_timeout_s: float = 2.0,
        keepalive_s: float = 1.0,
        silence_s: float = 1.0,
        clock_window_s: float = 10.0,
        clock_warmup_frames: int = 12,
    ) -> None:
        super().__init__()
        self.host = host
        self.command_port = command_port
        self.multicast = multicast
        self.local_ip = local_ip
        self.up_axis = up_axis
        self.required_bodies = list(bodies or [])
        self.connect_timeout_s = connect_timeout_s
        self.keepalive_s = keepalive_s
        self.silence_s = silence_s
        self._clock_window_s = clock_window_s
        self._clock_warmup_frames = clock_warmup_frames
        self._server: SimMotive | None = None
        self._ip = host  # the resolved address, set by connect
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._malformed_log = _RateLimitedLog()
        self._foreign_log = _RateLimitedLog()
        self._error_log = _RateLimitedLog()
        self._reset_state()

    @classmethod
    def for_server(cls, server: SimMotive, **kwargs: object) -> NatNetClient:
        """A client that starts ``server`` on ``connect`` and stops it on ``disconnect``."""
        config = server.config
        client = cls(
            server.host, server.command_port, multicast=config.multicast, up_axis=config.up_axis, **kwargs
        )  # type: ignore[arg-type]
        if server.config.multicast:
            client.local_ip = server.host
        client._server = server
        return client

    def _reset_state(self) -> None:
        self._info: nn.ServerInfo | None = None
        self._ids: dict[int, str] | None = None  # streaming id -> name; None while stale
        self._previous_ids: dict[int, str] = {}
        self._names: list[str] = []
        self._clock: ClockSync | None = None
        self._latest: MocapFrame | None = None
        self._last_number: int | None = None
        self._frames = 0
        self._drops = 0
        self._malformed = 0
        self._malformed_run = 0  # frames in a row that did not parse
        self._foreign = 0
        self._last_foreign: tuple[str, int] | None = None  # the last stray sender, for the messages
        self._adopted_port: int | None = None  # a data port taken from a sustained run (see _ADOPT_RUN)
        self._runs: dict[int, list[float]] = {}  # other port -> [frames in a row, last number]
        self._last_stream_mono = -np.inf  # when a frame last came from the stream's own port
        self._requeries = 0
        self._last_requery = 0.0
        self._reconnects = 0
        self._recent: collections.deque[tuple[float, float, float]] = collections.deque()
        self._tracking: dict[str, bool] = {}
        self._last_packet_mono = 0.0
        self._last_frame_mono: float | None = None
        self._first_frame_mono: float | None = None
        self._last_keepalive = 0.0
        self._last_connect_request = 0.0
        self._last_model_request = 0.0

    # --- MocapSource -----------------------------------------------------------------------------------
    @property
    def address(self) -> str:
        return f"{self.host}:{self.command_port}"

    @property
    def is_connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and self._info is not None

    @property
    def rigid_bodies(self) -> list[str]:
        return list(self._names)

    @property
    def sim_server(self) -> SimMotive | None:
        """The simulated Motive this client starts and stops (``open_mocap("sim")``), else ``None``."""
        return self._server

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The (ip, port) this client receives on in unicast (its command socket), once connected."""
        return self._cmd.getsockname() if self._cmd is not None else None

    @property
    def server_info(self) -> nn.ServerInfo | None:
        """The last server info received."""
        return self._info

    @property
    def latest(self) -> MocapFrame | None:
        return self._latest

    def connect(self) -> None:
        """Handshake with Motive and start receiving; see the module docstring for the errors."""
        if self.is_connected:
            return
        if self._server is not None:
            self._server.start()
            self.host, self.command_port = self._server.host, self._server.command_port
        check_port(self.command_port, f"NatNet server {self.address}")
        self._ip = resolve_host(self.host)
        self._reset_state()
        self._stop.clear()
        self._cmd = self._open_socket((self.local_ip if not self.multicast else "0.0.0.0", 0))
        self._thread = threading.Thread(target=self._receive_loop, name="natnet-receive", daemon=True)
        self._thread.start()
        try:
            self._handshake()
        except BaseException:
            self.disconnect()
            raise

    def _handshake(self) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        while self._info is None:
            self._send(nn.pack_request(nn.MessageId.CONNECT, "Ping"))
            with self._cond:
                self._cond.wait(min(0.25, max(0.0, deadline - time.monotonic())))
            if self._info is None and time.monotonic() >= deadline:
                other = self._last_foreign
                elsewhere = (
                    f" (a NatNet answer came from {other[0]}:{other[1]} instead: if that is Motive, give "
                    "that address and port)"
                    if other
                    else ""
                )
                raise DeviceNotFound(
                    f"no NatNet server answered at {self.address} within {self.connect_timeout_s:g} s"
                    f"{elsewhere}: check that Motive is running with streaming on (Edit > Settings > "
                    f"Streaming), the address and command port, unicast/multicast, and the firewall; {_HINT}"
                )
        info = self._info
        logger.info(
            "connected to %s %s at %s (NatNet %d.%d, %s, clock %d Hz)",
            info.app_name,
            ".".join(map(str, info.app_version)),
            self.address,
            *info.version,
            f"multicast {info.multicast_group}:{info.data_port}" if self.multicast else "unicast",
            info.clock_frequency_hz,
        )
        if self.multicast:
            self._data = self._open_multicast(info)
        while self._ids is None:
            self._send(nn.pack_request(nn.MessageId.REQUEST_MODEL_DEF))
            with self._cond:
                self._cond.wait(min(0.25, max(0.0, deadline - time.monotonic())))
            if self._ids is None and time.monotonic() >= deadline:
                raise ReadTimeout(
                    f"the NatNet server at {self.address} answered but sent no model definitions within "
                    f"{self.connect_timeout_s:g} s; {_HINT}"
                )
        missing = [name for name in self.required_bodies if name not in self._names]
        if missing:
            known = ", ".join(self._names) or "none"
            raise UnknownRigidBody(
                f"rigid bod{'y' if len(missing) == 1 else 'ies'} {', '.join(map(repr, missing))} not "
                f"streamed by Motive at {self.address}; known rigid bodies: {known}. Check the names in "
                "Motive's Assets pane and that they are set to stream"
            )

    def disconnect(self) -> None:
        """Stop receiving, tell a unicast server we are gone, close the sockets (safe to call twice)."""
        self._stop.set()
        if self._cmd is not None and not self.multicast and self._info is not None:
            self._send(nn.pack_request(nn.MessageId.DISCONNECT))
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._thread = None
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        self._cmd = self._data = None
        if self._server is not None:
            self._server.stop()
        with self._cond:
            self._cond.notify_all()

    def wait_frame(self, timeout_s: float = 1.0) -> MocapFrame:
        """The next frame to arrive (after this call); ``ReadTimeout`` naming the server if none does."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            start = self._frames
            while self._frames == start:
                left = deadline - time.monotonic()
                if left <= 0 or not self.is_connected:
                    raise ReadTimeout(
                        f"no NatNet frame from {self.address} within {timeout_s:g} s (is Motive live, not "
                        f"paused, with rigid bodies enabled?); {_HINT}"
                    )
                self._cond.wait(left)
            return self._latest  # type: ignore[return-value]  # set with every frame

    def stats(self) -> MocapStats:
        now = time.monotonic()
        with self._cond:
            recent = [r for r in self._recent if now - r[0] <= 1.0]
            info = self._info
            return MocapStats(
                source=f"natnet://{self.address}",
                connected=self.is_connected,
                rate_hz=self._rate(recent, now),
                frames=self._frames,
                drops=self._drops,
                malformed=self._malformed,
                foreign=self._foreign,
                requeries=self._requeries,
                software_latency_ms=float(np.mean([r[1] for r in recent])) if recent else None,
                system_latency_ms=float(np.mean([r[2] for r in recent])) if recent else None,
                last_frame_age_s=None if self._last_frame_mono is None else now - self._last_frame_mono,
                silent=self._silent(now),
                tracking=dict(self._tracking),
                clock_offset_s=self._clock.offset_s if self._clock else None,
                clock_resets=self._clock.resets if self._clock else 0,
                reconnects=self._reconnects,
                natnet_version="{}.{}".format(*info.version) if info else None,
                server=f"{info.app_name} {'.'.join(map(str, info.app_version))}" if info else None,
            )

    # --- sockets ---------------------------------------------------------------------------------------
    def _open_socket(self, bind: tuple[str, int]) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)  # bursts of frames while we are busy
            s.bind(bind)
        except OSError as exc:
            s.close()
            raise DeviceNotFound(f"cannot open a UDP socket on {bind[0]}:{bind[1]}: {exc}; {_HINT}") from exc
        stamp_arrivals(s)
        s.setblocking(False)
        return s

    def _open_multicast(self, info: nn.ServerInfo) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # other clients on this host share it
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind(("", info.data_port))
            membership = socket.inet_aton(info.multicast_group) + socket.inet_aton(self.local_ip)
            s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
            stamp_arrivals(s)
        except OSError as exc:
            s.close()
            raise DeviceNotFound(
                f"cannot join multicast group {info.multicast_group}:{info.data_port} on interface "
                f"{self.local_ip}: {exc}; pass the interface facing Motive as "
                f"natnet://HOST?multicast=1&local=IP, or use unicast; {_HINT}"
            ) from exc
        s.setblocking(False)
        return s

    def _send(self, packet: bytes) -> None:
        if self._cmd is None:
            return
        try:
            self._cmd.sendto(packet, (self._ip, self.command_port))
        except OSError as exc:  # network down, host unreachable: reported through stats, retried later
            self._error_log.warning("cannot send to NatNet server %s: %s", self.address, exc)

    # --- the receive thread ------------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        raise_thread_priority()  # frames are read as they come, whatever else the process does
        while not self._stop.is_set():
            try:
                sockets = [s for s in (self._cmd, self._data) if s is not None]
                readable, _, _ = select.select(sockets, [], [], 0.05)
                for s in readable:
                    self._drain(s)
                self._housekeeping(time.monotonic())
            except Exception as exc:  # the thread must survive anything; say what happened
                if self._stop.is_set():
                    return
                self._error_log.warning("NatNet receive loop error (continuing): %r", exc)
                time.sleep(0.05)

    def _drain(self, s: socket.socket) -> None:
        while True:
            try:
                packet, ancillary, _, addr = s.recvmsg(nn.MAX_PACKET_BYTES, _STAMP_SPACE)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue  # ICMP port unreachable from an earlier send: the server is down
            self.handle_packet(packet, arrival_time(ancillary), source=addr)

    def _from_server(self, message_id: int | None, source: tuple[str, int]) -> bool:
        """Whether a packet with ``message_id`` (``None``: no valid header) from ``source`` may be the
        server's: server info and model definitions only from the command port we talk to, anything
        else (frames, unicast or multicast) only from the server's address."""
        if message_id in _COMMAND_MESSAGES:
            return (source[0], source[1]) == (self._ip, self.command_port)
        return source[0] == self._ip

    def handle_packet(self, packet: bytes, t_received: float, source: tuple[str, int] | None = None) -> None:
        """Process one datagram received at host epoch ``t_received`` from ``source`` (``(ip, port)``;
        ``None``: trusted, e.g. a packet replayed in a test or benchmark); never raises on bad bytes.

        A packet from anywhere but the server (see :meth:`_from_server`) is dropped and counted in
        ``stats().foreign``: one stray server info must not replace the real server's version or clock.
        """
        message_id: int | None = None
        header_error: nn.MalformedPacket | None = None
        try:
            message_id, payload = nn.parse_header(packet)
        except nn.MalformedPacket as exc:
            header_error = exc
        now = time.monotonic()
        if source is not None and not self._from_server(message_id, source):
            self._count_foreign(source, f"message {message_id}", f"not the server {self.address}")
            return
        if (
            source is not None
            and message_id == nn.MessageId.FRAME_OF_DATA
            and not self._from_stream(source, payload, now)
        ):
            return
        gap, self._last_packet_mono = now - self._last_packet_mono, now
        try:
            if header_error is not None:
                raise header_error
            if message_id == nn.MessageId.SERVER_INFO:
                self._on_server_info(nn.parse_server_info(payload), gap)
            elif self._info is None:
                return  # nothing is parseable before we know the version
            elif message_id == nn.MessageId.FRAME_OF_DATA:
                try:
                    frame = nn.parse_frame(payload, self._info.version)
                except nn.MalformedPacket:
                    self._malformed_frame(now)
                    raise
                self._malformed_run = 0
                self._on_frame(frame, t_received)
            elif message_id == nn.MessageId.MODEL_DEF:
                self._on_model_defs(nn.parse_model_defs(payload, self._info.version))
            elif message_id == nn.MessageId.MESSAGE_STRING:
                logger.info("Motive says: %s", nn.parse_request(payload))
            elif message_id == nn.MessageId.UNRECOGNIZED_REQUEST:
                logger.debug("Motive did not recognise a request")
        except nn.MalformedPacket as exc:
            with self._cond:
                self._malformed += 1
            sender = f"{source[0]}:{source[1]}" if source is not None else f"the server {self.address}"
            self._malformed_log.warning("dropped a malformed NatNet packet from %s: %s", sender, exc)

    def _count_foreign(self, source: tuple[str, int], what: str, why: str) -> None:
        with self._cond:
            self._foreign += 1
            self._last_foreign = (source[0], source[1])
        self._foreign_log.warning(
            "ignored a NatNet packet (%s) from %s:%d: %s", what, source[0], source[1], why
        )

    def _from_stream(self, source: tuple[str, int], payload: memoryview, now: float) -> bool:
        """Whether a frame from the server's address comes from its stream: from the data port of its
        server info, the command port, or a port adopted from a sustained run of consecutive frames
        while the stream was silent (Motive restarted on another port). Frames from any other port (a
        replay, a forgery, a second sender on the Motive PC) are dropped, so they can never pass for a
        restart or make a good stream look silent."""
        port = source[1]
        info = self._info
        if (
            port == self.command_port
            or port == self._adopted_port
            or (info is not None and port == info.data_port)
        ):
            self._last_stream_mono = now
            self._runs.pop(port, None)
            return True
        number = nn.frame_number(payload)
        run = self._runs.get(port)
        if run is not None and number is not None and 0 < number - run[1] <= _REORDER_WINDOW:
            run[0] += 1
            run[1] = number
        else:
            if len(self._runs) >= _MAX_RUNS:
                self._runs.clear()
            run = self._runs[port] = [1.0, float(number if number is not None else -1)]
        if run[0] >= _ADOPT_RUN and now - self._last_stream_mono > self.silence_s:
            old = self._adopted_port if self._adopted_port is not None else (info.data_port if info else None)
            logger.warning(
                "NatNet frames now come from %s:%d (the stream from port %s fell silent and %d consecutive "
                "frames came from here): following them",
                source[0],
                port,
                old,
                int(run[0]),
            )
            self._adopted_port = port
            self._runs.clear()
            self._last_stream_mono = now
            return True
        self._count_foreign(
            source, "frame", "the server's address but not its data port (a replay or another sender?)"
        )
        return False

    def _malformed_frame(self, now: float) -> None:
        """A frame did not parse: after a run of them, ask the server for its server info again (the
        version we parse with may be wrong); its answer restarts the stream if it differs."""
        self._malformed_run += 1
        if self._malformed_run < _MALFORMED_RUN or now - self._last_requery < _REQUERY_INTERVAL_S:
            return
        self._last_requery = now
        with self._cond:
            self._requeries += 1
        logger.warning(
            "%d NatNet frames in a row from %s did not parse (NatNet %s assumed): asking for the server info "
            "again",
            self._malformed_run,
            self.address,
            "{}.{}".format(*self._info.version) if self._info else "?",
        )
        self._send(nn.pack_request(nn.MessageId.CONNECT, "Ping"))

    def _on_server_info(self, info: nn.ServerInfo, gap_s: float) -> None:
        """A server info: the handshake's answer, or (after a silence) a restarted Motive's."""
        reopen = False
        with self._cond:
            old = self._info
            self._info = info
            if old is None:
                self._clock = ClockSync(info.clock_frequency_hz, window_s=self._clock_window_s)
            elif old != info or (gap_s > self.silence_s and self._frames > 0):
                why = "new server info" if old != info else f"server info after {gap_s:.1f} s of silence"
                if old != info:
                    self._adopted_port = None  # the new server info names the data port
                self._restarted(why, info.clock_frequency_hz)
            elif gap_s > self.silence_s:  # the answer to our ping: the server is there, its frames are not
                self._error_log.warning(
                    "NatNet server %s answers but no frame has arrived since connecting: is Motive live "
                    "(not paused) with rigid bodies streaming%s?",
                    self.address,
                    "; in multicast, is local= this host's interface facing Motive" if self.multicast else "",
                )
                reopen = self.multicast and (old.data_port, old.multicast_group) != (
                    info.data_port,
                    info.multicast_group,
                )
            self._cond.notify_all()
        if reopen and self._data is not None:
            self._data.close()
            self._data = self._open_multicast(info)

    def _on_model_defs(self, defs: nn.ModelDefs) -> None:
        ids = {rb.id: rb.name for rb in defs.rigid_bodies}
        with self._cond:
            if ids != self._previous_ids:
                logger.info(
                    "rigid bodies streamed by %s: %s",
                    self.address,
                    ", ".join(f"{name} (id {i})" for i, name in ids.items()) or "none",
                )
            self._ids = self._previous_ids = ids
            self._names = list(ids.values())
            self._tracking = {name: self._tracking.get(name, False) for name in self._names}
            self._cond.notify_all()
        missing = [n for n in self.required_bodies if n not in ids.values()]
        if missing and self.is_connected:
            self._error_log.warning(
                "rigid bodies %s are no longer streamed by %s (known: %s)", missing, self.address, self._names
            )

    def _restarted(self, why: str, frequency_hz: int | None = None) -> None:
        """Motive restarted or came back: fetch the model definitions and the clock again (lock held)."""
        self._reconnects += 1
        self._ids = None
        self._last_number = None
        self._last_model_request = 0.0
        if self._clock is not None:
            self._clock.reset(frequency_hz)
        logger.warning(
            "NatNet server %s restarted or reconnected (%s); reloading model definitions", self.address, why
        )

    def _on_frame(self, frame: nn.FrameOfData, t_received: float) -> None:
        clock = self._clock
        if clock is None:
            return
        with self._cond:
            last = self._last_number
            n = frame.frame_number
            if last is not None and n <= last:
                if last - n <= _REORDER_WINDOW:
                    return  # duplicate or reordered datagram: the newer frame was already delivered
                self._restarted(f"frame numbers went back from {last} to {n}")
                return
            ids = self._ids
            if ids is None:
                return  # waiting for the model definitions of a restarted server
            if last is not None and n > last + 1:
                self._drops += n - last - 1
            self._last_number = n
            clock.observe(frame.stamp_transmit, t_received)
            if clock.samples <= self._clock_warmup_frames:
                return  # the first packets only feed the clock estimate: no frame carries its start-up error
            frame_out = self._mocap_frame(frame, ids, clock, t_received)
            f = clock.frequency_hz
            now = time.monotonic()
            self._recent.append(
                (
                    now,
                    (frame.stamp_transmit - frame.stamp_data_received) * 1e3 / f,
                    (frame.stamp_transmit - frame.stamp_camera_mid_exposure) * 1e3 / f,
                )
            )
            while self._recent and now - self._recent[0][0] > 1.0:
                self._recent.popleft()
            self._frames += 1
            self._latest = frame_out
            self._last_frame_mono = now
            if self._first_frame_mono is None:
                self._first_frame_mono = now
            self._tracking.update({name: s.valid for name, s in frame_out.bodies.items()})
            self._cond.notify_all()
        if frame.models_changed:
            self._send(nn.pack_request(nn.MessageId.REQUEST_MODEL_DEF))
        for fn in self._listeners_snapshot():
            try:
                fn(frame_out)
            except Exception as exc:  # a listener's bug must not stop the stream
                self._error_log.warning("mocap listener %r failed: %r", fn, exc)

    def _mocap_frame(
        self, frame: nn.FrameOfData, ids: dict[int, str], clock: ClockSync, t_received: float
    ) -> MocapFrame:
        rbs = [rb for rb in frame.rigid_bodies if rb.id in ids]
        bodies: dict[str, RigidBodySample] = {}
        if rbs:
            poses = np.array([(*rb.position, *rb.orientation) for rb in rbs], dtype=np.float64)
            valid = np.array([rb.tracking_valid for rb in rbs]) & (np.linalg.norm(poses[:, 3:], axis=1) > 0.5)
            if valid.any():
                good = poses[valid]
                poses[valid] = y_up_to_z_up(good) if self.up_axis == "y" else good
            poses[~valid] = _NAN_POSE
            bodies = {ids[rb.id]: RigidBodySample(poses[i], bool(valid[i])) for i, rb in enumerate(rbs)}
        return MocapFrame(
            frame_number=frame.frame_number,
            t_exposure=clock.to_host(frame.stamp_camera_mid_exposure),
            t_received=t_received,
            bodies=bodies,
            server_timestamp=frame.timestamp,
            precision_timestamp=frame.precision_timestamp,
        )

    def _rate(self, recent: list[tuple[float, float, float]], now: float) -> float:
        """Frames in the last second, per second (over less than a second just after connecting)."""
        if self._first_frame_mono is None:
            return 0.0
        return len(recent) / min(1.0, max(now - self._first_frame_mono, 1e-3))

    def _silent(self, now: float) -> bool:
        return self._info is not None and now - self._last_packet_mono > self.silence_s

    def _housekeeping(self, now: float) -> None:
        if self._info is None:
            return  # connect() drives the handshake
        silent = now - self._last_packet_mono > self.silence_s
        if silent and now - self._last_connect_request > self.keepalive_s:
            # Motive stopped or restarted: ask again; its server info restarts the stream.
            self._last_connect_request = now
            self._send(nn.pack_request(nn.MessageId.CONNECT, "Ping"))
        if not self.multicast and now - self._last_keepalive > self.keepalive_s:
            self._last_keepalive = now
            self._send(nn.pack_request(nn.MessageId.KEEP_ALIVE))
        if self._ids is None and now - self._last_model_request > 0.25:
            self._last_model_request = now
            self._send(nn.pack_request(nn.MessageId.REQUEST_MODEL_DEF))


# The kernel stamps each datagram when it arrives (Linux SO_TIMESTAMPNS, a struct timespec): a receive
# thread that runs late (a busy process, a starved core) then still knows when each packet came, so the
# clock estimate and t_received are not shifted by the stall. Elsewhere: the time it is read.
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None
_TIMESPEC = struct.Struct("@ll")
_STAMP_SPACE = socket.CMSG_SPACE(_TIMESPEC.size)


def stamp_arrivals(s: socket.socket) -> None:
    """Ask the kernel to stamp each datagram of ``s`` on arrival (no-op where it cannot)."""
    if _SO_TIMESTAMPNS is not None:
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)


def arrival_time(ancillary: list[tuple[int, int, bytes]]) -> float:
    """Host epoch time a datagram arrived (the kernel's stamp from ``recvmsg``'s ancillary data), or now."""
    now = time.time()
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            stamp = sec + nsec * 1e-9
            if now - 60.0 < stamp <= now + 1e-3:  # sane, or not a stamp we understand
                return stamp
    return now


def resolve_host(host: str) -> str:
    """The IPv4 address of ``host``; ``DeviceNotFound`` saying so when the name does not resolve.

    Resolving up front turns a mistyped host name into that message, instead of a server that
    "does not answer", and spares a DNS lookup per packet.
    """
    if ":" in host:
        raise DeviceNotFound(
            f"{host!r} is an IPv6 address, which NatNet does not support (Motive streams over IPv4): give "
            "Motive's IPv4 address or host name"
        )
    try:
        return socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
    except (socket.gaierror, UnicodeError) as exc:
        raise DeviceNotFound(
            f"cannot resolve the host name {host!r} ({exc}): check the spelling, or give Motive's IP address"
        ) from None


def probe_natnet(host: str, port: int = nn.DEFAULT_COMMAND_PORT, timeout_s: float = 1.0) -> nn.ServerInfo:
    """Ask the server at ``host:port`` for its server info (``unit-collect devices``).

    Returns the :class:`~hardware.natnet.protocol.ServerInfo`; raises ``MocapSpecError`` for a port
    outside 1-65535, ``DeviceNotFound`` when the host name does not resolve, when nothing answers within
    ``timeout_s``, or when the answer is not valid NatNet 3.0+.
    """
    port = check_port(port, f"NatNet server {host}:{port}")
    address = (resolve_host(host), port)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", 0))
        deadline = time.monotonic() + timeout_s
        last_error = "no answer"
        while (left := deadline - time.monotonic()) > 0:
            s.sendto(nn.pack_request(nn.MessageId.CONNECT, "Ping"), address)
            s.settimeout(min(0.25, left))
            try:
                packet, _ = s.recvfrom(nn.MAX_PACKET_BYTES)
            except (TimeoutError, ConnectionRefusedError):
                continue
            try:
                message_id, payload = nn.parse_header(packet)
                if message_id == nn.MessageId.SERVER_INFO:
                    info = nn.parse_server_info(payload)
                    # Polite in unicast: Motive would otherwise stream to us until we stop keep-aliving.
                    s.sendto(nn.pack_request(nn.MessageId.DISCONNECT), address)
                    return info
            except nn.MalformedPacket as exc:
                last_error = f"invalid answer: {exc}"
    except OSError as exc:
        raise DeviceNotFound(f"cannot reach a NatNet server at {host}:{port}: {exc}") from exc
    finally:
        s.close()
    raise DeviceNotFound(
        f"no NatNet server at {host}:{port} ({last_error} within {timeout_s:g} s): is Motive running "
        "with streaming on, and is this the right address and command port?"
    )


__all__ = ["NatNetClient", "probe_natnet", "resolve_host"]
