"""A simulated Motive: a NatNet 4.1 server on this host, streaming the simulated truth.

It behaves like Motive as a client sees it. It answers connect requests with a server info that carries
a clock frequency, model-definition requests with rigid bodies ``sensor`` and ``usb_plug`` (names
configurable, with markers), text commands with a response, and unknown requests with "unrecognized".
In unicast it sends each frame to every address a connect or keep-alive came from, and forgets an
address that stopped keep-aliving; in multicast it sends each frame to the group. Frames come at the
camera rate (120 Hz by default, up to 360 Hz) with real timestamps on its own tick clock (camera
mid-exposure, data received, transmit, and a 4.1 precision timestamp), driven by a
:class:`hardware.sim.scenario.Scenario` (the same one the simulated GelSight Mini follows), converted
to Motive's Y-up world. Jitter, tracking drop-outs and packet loss are optional and deterministic for
a seed.

Use it in a thread (``with SimMotive(config) as motive: ...``, ports 0 pick free ports: read
``motive.command_port``), or blocking: ``run_sim_motive(host=..., rate_hz=...)`` (the
``unit-collect sim-motive`` command).
"""

from __future__ import annotations

import errno
import logging
import math
import socket
import threading
import time
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from hardware.natnet import protocol as nn
from hardware.sim.scenario import Motion
from unit_collect.core import geometry as geo

if TYPE_CHECKING:
    from hardware.sim.scenario import Scenario

logger = logging.getLogger(__name__)

# Marker layout of each simulated rigid body, in its own frame (metres): an asymmetric cross, as real
# rigid bodies need to be unambiguous.
_MARKER_OFFSETS = np.array([[0.03, 0.0, 0.0], [-0.02, 0.0, 0.0], [0.0, 0.025, 0.0], [0.0, -0.015, 0.01]])
_Z_UP_IN_Y_UP = geo.pose_inverse(np.concatenate([np.zeros(3), geo.Y_UP_TO_Z_UP]))


class SimMotiveConfig(BaseModel):
    """Settings of the simulated Motive (also the options of ``unit-collect sim-motive``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = Field("127.0.0.1", description="interface address to serve on")
    command_port: int = Field(nn.DEFAULT_COMMAND_PORT, ge=0, le=65535, description="0: any free port")
    data_port: int = Field(nn.DEFAULT_DATA_PORT, ge=0, le=65535, description="0: any free port")
    rate_hz: float = Field(120.0, gt=0.0, le=360.0, description="camera frame rate")
    multicast: bool = Field(False, description="stream to the multicast group instead of unicast clients")
    multicast_group: str = Field(nn.DEFAULT_MULTICAST_GROUP, description="multicast group address")
    sensor_body: str = Field("sensor", min_length=1, description="rigid body name of the sensor")
    object_body: str = Field("usb_plug", min_length=1, description="rigid body name of the held object")
    object: str = Field("usb_plug", description="scenario object (hardware.sim.objects)")
    seed: int = Field(0, ge=0, description="seed of the trajectory and of the faults")
    motion: Motion = Field("random", description="scenario motion: press, roll, slide, twist, random, pose")
    start_time: float | None = Field(
        None, ge=-1e10, le=1e10, allow_inf_nan=False, description="scenario start (host epoch s); None: now"
    )
    natnet_version: tuple[int, int] = Field((4, 1), description="bitstream version to speak (3.0 to 4.2)")
    clock_frequency_hz: int = Field(
        10_000_000, ge=nn.MIN_CLOCK_FREQUENCY_HZ, description="ticks per second of the server clock"
    )
    up_axis: Literal["y", "z"] = Field("y", description="Motive streams Y up by default")
    latency_ms: float = Field(2.5, ge=0.0, le=100.0, description="mid-exposure to data received")
    jitter_ms: float = Field(0.0, ge=0.0, le=100.0, description="extra random delay before each send")
    dropout_prob: float = Field(0.0, ge=0.0, le=1.0, description="per frame and body: a drop-out starts")
    dropout_s: float = Field(0.1, gt=0.0, le=10.0, description="length of a tracking drop-out")
    loss_prob: float = Field(0.0, ge=0.0, le=1.0, description="per frame: the packet is not sent")
    client_timeout_s: float = Field(3.0, gt=0.0, description="forget unicast clients silent this long")
    first_body_id: int = Field(1, ge=0, description="streaming id of the first rigid body")
    app_name: str = Field("Motive (simulated)", max_length=255)

    @model_validator(mode="after")
    def _check(self) -> SimMotiveConfig:
        if not nn.OLDEST_VERSION <= self.natnet_version <= nn.NEWEST_VERSION:
            raise ValueError(f"natnet_version {self.natnet_version} is outside 3.0 to 4.2")
        if self.sensor_body == self.object_body:
            raise ValueError("sensor_body and object_body must differ")
        if self.command_port == self.data_port != 0:
            raise ValueError(f"the command and data ports are both {self.data_port}: the ports must differ")
        return self


def _to_motive_world(poses: np.ndarray, up_axis: str) -> np.ndarray:
    """Z-up world poses ``(N, 7)`` as Motive streams them (Y up unless set to Z up)."""
    if up_axis == "z":
        return poses
    return geo.pose_compose(np.broadcast_to(_Z_UP_IN_Y_UP, poses.shape), poses)


class SimMotive:
    """The simulated NatNet server. ``start()``/``stop()`` or a ``with`` block; ``serve()`` blocks."""

    def __init__(self, config: SimMotiveConfig | None = None, *, scenario: Scenario | None = None) -> None:
        self.config = config or SimMotiveConfig()
        c = self.config
        if scenario is None:
            from hardware.sim.scenario import Scenario

            start = time.time() if c.start_time is None else c.start_time
            scenario = Scenario(c.object, c.seed, c.motion, start)
        self.scenario = scenario
        self.bodies = (c.sensor_body, c.object_body)
        self.model_defs = nn.ModelDefs(
            marker_sets=tuple(
                nn.MarkerSetDef(name, tuple(f"{name}_{i + 1}" for i in range(len(_MARKER_OFFSETS))))
                for name in self.bodies
            ),
            rigid_bodies=tuple(
                nn.RigidBodyDef(
                    name,
                    c.first_body_id + i,
                    marker_positions=tuple(map(tuple, _MARKER_OFFSETS)),
                )
                for i, name in enumerate(self.bodies)
            ),
        )
        self.frames_sent = 0
        self.frames_lost = 0  # frames not sent: loss_prob, or skipped late (below)
        self.frames_late = 0  # of those, skipped because this process stalled (not the seed's doing)
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._clients: dict[tuple[str, int], float] = {}  # address -> monotonic time of its last request
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_packet = b""
        # The server's tick clock starts at an arbitrary "uptime", unrelated to this host's epoch.
        uptime_s = np.random.default_rng([c.seed, 13]).uniform(1e3, 1e5)
        self._tick0 = int(uptime_s * c.clock_frequency_hz)
        self._rng = np.random.default_rng([c.seed, 11])
        self._mono0, self._epoch0 = time.monotonic(), time.time()  # restarted by start()

    # --- lifecycle ----------------------------------------------------------------------------------
    @property
    def command_port(self) -> int:
        """The bound command port (valid after ``start``)."""
        return self._cmd.getsockname()[1] if self._cmd else self.config.command_port

    @property
    def data_port(self) -> int:
        """The bound data port (valid after ``start``)."""
        return self._data.getsockname()[1] if self._data else self.config.data_port

    @property
    def host(self) -> str:
        return self.config.host

    @property
    def running(self) -> bool:
        return bool(self._threads) and all(t.is_alive() for t in self._threads) and not self._stop.is_set()

    @property
    def clients(self) -> list[tuple[str, int]]:
        """Unicast client addresses being streamed to."""
        with self._lock:
            return list(self._clients)

    @property
    def server_info(self) -> nn.ServerInfo:
        c = self.config
        return nn.ServerInfo(
            app_name=c.app_name,
            app_version=(3, 1, 0, 0),
            natnet_version=(*c.natnet_version, 0, 0),
            clock_frequency_hz=c.clock_frequency_hz,
            data_port=self.data_port,
            multicast=c.multicast,
            multicast_group=c.multicast_group,
        )

    def start(self) -> SimMotive:
        """Bind the sockets and stream from background threads; raises ``OSError`` if a port is taken."""
        if self.running:
            return self
        c = self.config
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd.bind((c.host, c.command_port))
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # clients may bind it too (multicast)
            data.bind((c.host, c.data_port))
            if c.multicast:
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(c.host))
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        except OSError as exc:
            cmd.close()
            data.close()
            if isinstance(exc, socket.gaierror):
                why = f"cannot resolve the host {c.host!r} ({exc}); give an IPv4 address of this machine"
            elif exc.errno == errno.EADDRNOTAVAIL:
                why = f"{c.host} is not an address of this machine ({exc}); use 127.0.0.1 or one of its own"
            else:
                why = f"{exc} (is Motive or another sim-motive running? choose other ports)"
            raise OSError(
                f"simulated Motive cannot bind {c.host} ports {c.command_port}/{c.data_port}: {why}"
            ) from exc
        cmd.settimeout(0.1)
        self._cmd, self._data = cmd, data
        self._stop.clear()
        self._rng = np.random.default_rng([c.seed, 11])  # the faults of a run depend on the seed only
        self._mono0, self._epoch0 = time.monotonic(), time.time()
        self._threads = [
            threading.Thread(target=self._command_loop, name="sim-motive-commands", daemon=True),
            threading.Thread(target=self._stream_loop, name="sim-motive-stream", daemon=True),
        ]
        for t in self._threads:
            t.start()
        mode = f"multicast {c.multicast_group}:{self.data_port}" if c.multicast else "unicast"
        logger.info(
            "simulated Motive on %s:%d (%s, NatNet %d.%d, %.0f Hz, bodies %s)",
            c.host,
            self.command_port,
            mode,
            *c.natnet_version,
            c.rate_hz,
            ", ".join(self.bodies),
        )
        return self

    def stop(self) -> None:
        """Stop streaming and close the sockets (safe to call twice)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        self._cmd = self._data = None
        with self._lock:
            self._clients.clear()

    def serve(self, stop_event: threading.Event | None = None) -> None:
        """Run until ``stop_event`` is set or Ctrl-C."""
        self.start()
        try:
            while not (stop_event is not None and stop_event.is_set()) and self.running:
                time.sleep(0.1)
        except KeyboardInterrupt:
            logger.info("simulated Motive interrupted")
        finally:
            self.stop()

    def __enter__(self) -> SimMotive:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- the clock ------------------------------------------------------------------------------------
    def ticks(self, mono: float) -> int:
        """Server clock ticks at host monotonic time ``mono``."""
        return self._tick0 + round((mono - self._mono0) * self.config.clock_frequency_hz)

    def epoch_of(self, mono: float) -> float:
        """Host epoch seconds at host monotonic time ``mono`` (the scenario's time axis)."""
        return self._epoch0 + (mono - self._mono0)

    def exposure_time(self, frame_number: int) -> float:
        """The true camera mid-exposure time of a frame (host epoch s): what a client should recover."""
        return self.epoch_of(self._mono0 + frame_number / self.config.rate_hz)

    # --- commands -------------------------------------------------------------------------------------
    def _command_loop(self) -> None:
        cmd = self._cmd
        if cmd is None:
            return
        while not self._stop.is_set():
            try:
                packet, addr = cmd.recvfrom(nn.MAX_PACKET_BYTES)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue  # e.g. ICMP port unreachable from a client that went away
            try:
                reply = self._handle_request(packet, addr)
                if reply:
                    cmd.sendto(reply, addr)
            except nn.MalformedPacket as exc:
                logger.debug("ignoring a malformed request from %s: %s", addr, exc)
            except OSError as exc:
                logger.debug("cannot answer %s: %s", addr, exc)

    def _handle_request(self, packet: bytes, addr: tuple[str, int]) -> bytes | None:
        message_id, _payload = nn.parse_header(packet)
        version = self.config.natnet_version
        if message_id in (nn.MessageId.CONNECT, nn.MessageId.KEEP_ALIVE):
            with self._lock:
                if addr not in self._clients:
                    logger.info("NatNet client %s:%d connected", *addr)
                self._clients[addr] = time.monotonic()
            return nn.pack_server_info(self.server_info) if message_id == nn.MessageId.CONNECT else None
        if message_id == nn.MessageId.REQUEST_MODEL_DEF:
            return nn.pack_model_defs(self.model_defs, version)
        if message_id == nn.MessageId.REQUEST_FRAME:
            return self._last_packet or None
        if message_id == nn.MessageId.REQUEST:
            return nn.pack_response(0)
        if message_id == nn.MessageId.DISCONNECT:
            with self._lock:
                if self._clients.pop(addr, None) is not None:
                    logger.info("NatNet client %s:%d disconnected", *addr)
            return None
        return nn.pack_message(nn.MessageId.UNRECOGNIZED_REQUEST)

    # --- streaming ------------------------------------------------------------------------------------
    def _stream_loop(self) -> None:
        try:
            self._stream()
        except Exception:  # say why the stream stopped; serve() then returns
            logger.exception("simulated Motive stopped streaming")

    def _stream(self) -> None:
        c = self.config
        period = 1.0 / c.rate_hz
        block = max(1, math.ceil(c.rate_hz / 8))  # scenario evaluated in blocks: vectorised, cheap
        dropout_frames = max(1, round(c.dropout_s * c.rate_hz))
        dropped_until = np.zeros(len(self.bodies), dtype=np.int64)
        k = 0
        poses = np.empty((block, 2, 7))
        while not self._stop.is_set():
            i = k % block
            if i == 0:
                monos = self._mono0 + (k + 1 + np.arange(block)) * period
                world = self.scenario.world_poses(self._epoch0 + (monos - self._mono0))  # 2 x (B, 7), Z up
                flat = np.stack(world, axis=1).reshape(-1, 7)
                poses = _to_motive_world(flat, c.up_axis).reshape(block, 2, 7)
            # Per frame draws in a fixed order, so the faults depend on the seed only.
            lose = self._rng.random() < c.loss_prob
            jitter = self._rng.random() * c.jitter_ms * 1e-3
            starts = self._rng.random(len(self.bodies)) < c.dropout_prob
            dropped_until = np.where(starts & (dropped_until <= k), k + dropout_frames, dropped_until)
            tracked = dropped_until <= k

            mid = self._mono0 + (k + 1) * period
            received = mid + c.latency_ms * 1e-3
            send_at = received + jitter
            if self._stop.wait(max(0.0, send_at - time.monotonic())):
                return
            late = time.monotonic() - send_at
            k += 1
            if late > 0.25:  # this process stalled: skip frames as a busy Motive would
                self.frames_lost += 1
                self.frames_late += 1
                continue
            packet = self._pack(k, poses[i], tracked, mid, received, time.monotonic())
            self._last_packet = packet
            if lose:
                self.frames_lost += 1
                continue
            self._send(packet)

    def frame_packet(self, k: int) -> bytes:
        """The datagram of frame ``k`` (1-based), every body tracked, sent 0.5 ms after data received."""
        mid = self._mono0 + k * (1.0 / self.config.rate_hz)
        world = self.scenario.world_poses(np.array([self.epoch_of(mid)]))
        poses = _to_motive_world(np.concatenate(world, axis=0), self.config.up_axis)
        received = mid + self.config.latency_ms * 1e-3
        return self._pack(k, poses, np.ones(len(self.bodies), bool), mid, received, received + 0.0005)

    def _pack(
        self, k: int, poses: np.ndarray, tracked: np.ndarray, mid: float, received: float, transmit: float
    ) -> bytes:
        """Frame ``k``'s datagram; ``mid``/``received``/``transmit`` are host monotonic times."""
        c = self.config
        bodies = []
        marker_sets = []
        labeled = []
        for j, name in enumerate(self.bodies):
            rb_id = c.first_body_id + j
            pose = poses[j]
            if tracked[j]:
                markers = pose[:3] + geo.quat_rotate(pose[3:], _MARKER_OFFSETS)
                bodies.append(nn.RigidBodyData(rb_id, tuple(pose[:3]), tuple(pose[3:]), 0.0003, 1))
            else:  # Motive keeps the body in the frame, untracked, with a zero pose
                markers = np.zeros_like(_MARKER_OFFSETS)
                bodies.append(nn.RigidBodyData(rb_id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), 0.0, 0))
            marker_sets.append((name, tuple(map(tuple, markers))))
            labeled += [
                nn.LabeledMarker((rb_id << 16) | (m + 1), tuple(p), 0.012, 0 if tracked[j] else 1, 0.0002)
                for m, p in enumerate(markers)
            ]
        exposure_epoch = self.epoch_of(mid)
        frac = exposure_epoch % 1.0
        frame = nn.FrameOfData(
            frame_number=k,
            rigid_bodies=tuple(bodies),
            marker_sets=tuple(marker_sets),
            labeled_markers=tuple(labeled),
            timestamp=k / c.rate_hz,
            stamp_camera_mid_exposure=self.ticks(mid),
            stamp_data_received=self.ticks(received),
            stamp_transmit=self.ticks(transmit),
            precision_timestamp_s=int(exposure_epoch),
            precision_timestamp_frac=min(int(frac * 2**32), 2**32 - 1),
        )
        return nn.pack_frame(frame, c.natnet_version)

    def _send(self, packet: bytes) -> None:
        c = self.config
        data = self._data
        if data is None:
            return
        if c.multicast:
            targets = [(c.multicast_group, self.data_port)]
        else:
            now = time.monotonic()
            with self._lock:
                for addr in [a for a, seen in self._clients.items() if now - seen > c.client_timeout_s]:
                    logger.info("NatNet client %s:%d stopped keep-aliving; dropped", *addr)
                    del self._clients[addr]
                targets = list(self._clients)
        for addr in targets:
            try:
                data.sendto(packet, addr)
            except OSError as exc:  # a client's port closed, or no multicast route
                logger.debug("cannot send a frame to %s: %s", addr, exc)
        self.frames_sent += 1


def run_sim_motive(config: SimMotiveConfig | None = None, /, **fields: object) -> None:
    """Serve a simulated Motive until Ctrl-C (``unit-collect sim-motive``).

    Pass a :class:`SimMotiveConfig` or its fields as keywords (``host``, ``command_port``,
    ``data_port``, ``rate_hz``, ``multicast``, ``sensor_body``, ``object_body``, ``object``, ``seed``,
    ``motion``, ``start_time``, ``jitter_ms``, ``dropout_prob``, ``loss_prob``, ...); unknown names
    are rejected by validation. A ``stop_event`` (``threading.Event``) keyword ends it too.
    """
    stop_event = fields.pop("stop_event", None)
    if config is None:
        config = SimMotiveConfig(**fields)  # type: ignore[arg-type]
    elif fields:
        config = SimMotiveConfig(**{**config.model_dump(), **fields})
    SimMotive(config).serve(stop_event)  # type: ignore[arg-type]
