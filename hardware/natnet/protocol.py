"""The NatNet wire format (3.0 to 4.2): message ids, typed messages, ``pack_*`` and ``parse_*``.

Every packet is little-endian: a ``uint16`` message id, a ``uint16`` payload size, then the payload.
What changes between versions (reference.md section 5):

- 3.0: high-resolution clock frequency in the server info; camera mid-exposure, data-received and
  transmit timestamps (ticks) in each frame; rigid body markers moved to the model definitions.
- 4.0: rigid body marker names in the model definitions.
- 4.1: every frame section and every model-definition dataset starts with its byte size; an asset
  section after the skeletons; a precision timestamp (seconds + fraction) before the frame params.
- 4.2: rigid body definitions carry an orientation quaternion.

Parsing raises only :class:`MalformedPacket` (a ``ValueError``), whatever the bytes: the receive
loop catches it, counts it and carries on. The tests fuzz this promise.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum

Version = tuple[int, int]
Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]

OLDEST_VERSION: Version = (3, 0)
NEWEST_VERSION: Version = (4, 2)
DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"
MAX_PACKET_BYTES = 65507  # the largest UDP payload over IPv4
# Motive's clock is the Windows performance counter (10 MHz, or a few MHz on older systems); a server
# info claiming a slower one (a stray or corrupt packet) would turn every timestamp into nonsense.
MIN_CLOCK_FREQUENCY_HZ = 1000
_NAME_BYTES = 256  # fixed-size application name in the server info


class MessageId(IntEnum):
    """NatNet message ids (the first ``uint16`` of every packet)."""

    CONNECT = 0
    SERVER_INFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODEL_DEF = 4
    MODEL_DEF = 5
    REQUEST_FRAME = 6
    FRAME_OF_DATA = 7
    MESSAGE_STRING = 8
    DISCONNECT = 9
    KEEP_ALIVE = 10
    UNRECOGNIZED_REQUEST = 100


class DatasetType(IntEnum):
    """Types of the datasets in a model-definition message."""

    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


class MalformedPacket(ValueError):
    """A packet is truncated, inconsistent or of an unsupported version (the message says where)."""


# --- messages -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ServerInfo:
    """Motive's answer to a connect request."""

    app_name: str = "Motive"
    app_version: tuple[int, int, int, int] = (3, 1, 0, 0)
    natnet_version: tuple[int, int, int, int] = (4, 1, 0, 0)
    clock_frequency_hz: int = 10_000_000  # ticks per second of the server's high-resolution clock
    data_port: int = DEFAULT_DATA_PORT
    multicast: bool = False
    multicast_group: str = DEFAULT_MULTICAST_GROUP

    @property
    def version(self) -> Version:
        """The NatNet (major, minor) that the server's frames and model definitions follow."""
        return self.natnet_version[0], self.natnet_version[1]

    def __str__(self) -> str:
        mode = f"multicast {self.multicast_group}:{self.data_port}" if self.multicast else "unicast"
        return (
            f"{self.app_name} {'.'.join(map(str, self.app_version))}, "
            f"NatNet {self.version[0]}.{self.version[1]}, {mode}, clock {self.clock_frequency_hz} Hz"
        )


@dataclass(frozen=True)
class MarkerSetDef:
    """A named set of markers (dataset type 0)."""

    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class RigidBodyDef:
    """A rigid body's definition (dataset type 1): its name and the id that frames use for it."""

    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    orientation: Vec4 = (0.0, 0.0, 0.0, 1.0)  # xyzw; on the wire from 4.2 on
    marker_positions: tuple[Vec3, ...] = ()
    marker_labels: tuple[int, ...] = ()
    marker_names: tuple[str, ...] = ()  # on the wire from 4.0 on


@dataclass(frozen=True)
class SkeletonDef:
    """A skeleton (dataset type 2): a name and its bones as rigid bodies."""

    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDef, ...] = ()


@dataclass(frozen=True)
class ModelDefs:
    """The model-definition message. Datasets of other types are counted in ``skipped``."""

    marker_sets: tuple[MarkerSetDef, ...] = ()
    rigid_bodies: tuple[RigidBodyDef, ...] = ()
    skeletons: tuple[SkeletonDef, ...] = ()
    skipped: int = 0

    def rigid_body_ids(self) -> dict[str, int]:
        """Rigid body name -> id, the map that turns a frame's ids into names."""
        return {rb.name: rb.id for rb in self.rigid_bodies}


@dataclass(frozen=True, slots=True)
class RigidBodyData:
    """One rigid body in a frame, in Motive's world (Y up unless Motive is set to Z up)."""

    id: int
    position: Vec3
    orientation: Vec4  # xyzw
    mean_error: float = 0.0
    params: int = 1

    @property
    def tracking_valid(self) -> bool:
        """Params bit 0: Motive tracked the body in this frame."""
        return bool(self.params & 0x01)


@dataclass(frozen=True)
class LabeledMarker:
    """A labeled marker (also the marker record of an asset)."""

    id: int
    position: Vec3
    size: float = 0.01
    params: int = 0
    residual: float = 0.0


@dataclass(frozen=True)
class Skeleton:
    """A skeleton in a frame."""

    id: int
    rigid_bodies: tuple[RigidBodyData, ...] = ()


@dataclass(frozen=True)
class Asset:
    """An asset in a frame (4.1 and later)."""

    id: int
    rigid_bodies: tuple[RigidBodyData, ...] = ()
    markers: tuple[LabeledMarker, ...] = ()


@dataclass(frozen=True)
class AnalogData:
    """A force plate or device in a frame: per channel, the samples of this frame."""

    id: int
    channels: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True)
class FrameOfData:
    """One frame of mocap data. Timestamps ``stamp_*`` are ticks of the server's clock."""

    frame_number: int
    rigid_bodies: tuple[RigidBodyData, ...] = ()
    marker_sets: tuple[tuple[str, tuple[Vec3, ...]], ...] = ()
    unlabeled_markers: tuple[Vec3, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogData, ...] = ()
    devices: tuple[AnalogData, ...] = ()
    timecode: int = 0
    timecode_sub: int = 0
    timestamp: float = 0.0  # seconds since Motive started streaming
    stamp_camera_mid_exposure: int = 0
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_s: int = 0  # 4.1: eSync/PTP seconds (0 when no precision time source)
    precision_timestamp_frac: int = 0  # 4.1: fraction of a second in units of 2**-32
    params: int = 0
    sections: dict[str, int] = field(default_factory=dict, compare=False)  # 4.1 byte size per section

    @property
    def is_recording(self) -> bool:
        """Params bit 0: Motive is recording."""
        return bool(self.params & 0x01)

    @property
    def models_changed(self) -> bool:
        """Params bit 1: the tracked models changed; request the model definitions again."""
        return bool(self.params & 0x02)

    @property
    def precision_timestamp(self) -> float | None:
        """The 4.1 precision timestamp in seconds, or ``None`` when the server has no such source."""
        if self.precision_timestamp_s == 0 and self.precision_timestamp_frac == 0:
            return None
        return self.precision_timestamp_s + self.precision_timestamp_frac / 2**32


# --- reading --------------------------------------------------------------------------------------------

_U16 = struct.Struct("<H")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_F32 = struct.Struct("<f")
_HEADER = struct.Struct("<HH")
_VEC3 = struct.Struct("<3f")
_VEC4 = struct.Struct("<4f")
_RIGID_BODY = struct.Struct("<i3f4ffH")  # id, position, orientation, mean error, params
_LABELED = struct.Struct("<i3ffHf")  # id, position, size, params, residual
_SUFFIX = struct.Struct("<IId3Q")  # timecode, sub, timestamp, mid-exposure, received, transmit
_PRECISION = struct.Struct("<II")
_SERVER_TAIL = struct.Struct("<QHB4B")
_SECTIONS = (
    "marker_sets",
    "unlabeled_markers",
    "rigid_bodies",
    "skeletons",
    "assets",
    "labeled_markers",
    "force_plates",
    "devices",
)


# The smallest encoding of one element of each frame section: bounds impossible counts early.
_MIN_ITEM_BYTES = {
    "marker_sets": 5,
    "unlabeled_markers": 12,
    "rigid_bodies": _RIGID_BODY.size,
    "skeletons": 8,
    "assets": 12,
    "labeled_markers": _LABELED.size,
    "force_plates": 8,
    "devices": 8,
}


class _Reader:
    """Bounds-checked cursor over a payload; every failure becomes :class:`MalformedPacket`."""

    __slots__ = ("buf", "end", "pos", "what")

    def __init__(self, buf: bytes | memoryview, what: str) -> None:
        self.buf = buf
        self.pos = 0
        self.end = len(buf)
        self.what = what

    def fail(self, why: str) -> MalformedPacket:
        return MalformedPacket(f"{self.what}: {why} at byte {self.pos} of {self.end}")

    def take(self, s: struct.Struct) -> tuple:
        if self.pos + s.size > self.end:
            raise self.fail(f"truncated (needs {s.size} more bytes)")
        values = s.unpack_from(self.buf, self.pos)
        self.pos += s.size
        return values

    def int32(self) -> int:
        return self.take(_I32)[0]

    def count(self, min_item_bytes: int, what: str) -> int:
        """A non-negative element count that fits in what is left of the payload."""
        n = self.take(_I32)[0]
        if n < 0 or n * min_item_bytes > self.end - self.pos:
            raise self.fail(f"impossible {what} count {n}")
        return n

    def string(self) -> str:
        stop = bytes(self.buf[self.pos : self.end]).find(b"\0")
        if stop < 0:
            raise self.fail("unterminated string")
        text = bytes(self.buf[self.pos : self.pos + stop]).decode("utf-8", errors="replace")
        self.pos += stop + 1
        return text

    def skip(self, n: int) -> None:
        if n < 0 or self.pos + n > self.end:
            raise self.fail(f"cannot skip {n} bytes")
        self.pos += n


def _check_version(version: Version) -> None:
    if tuple(version) < OLDEST_VERSION or version[0] > NEWEST_VERSION[0]:
        raise MalformedPacket(
            f"NatNet {version[0]}.{version[1]} is not supported (3.0 to 4.2): set Motive's streaming "
            "to a NatNet 3.0 or later bitstream"
        )


_FRAME_NUMBER = struct.Struct("<i")


def parse_header(packet: bytes | memoryview) -> tuple[int, memoryview]:
    """``(message id, payload)`` of one datagram; trailing bytes past the declared size are ignored."""
    if len(packet) < _HEADER.size:
        raise MalformedPacket(f"packet of {len(packet)} bytes is shorter than the 4-byte header")
    message_id, size = _HEADER.unpack_from(packet, 0)
    if size > len(packet) - _HEADER.size:
        raise MalformedPacket(
            f"message {message_id} declares {size} payload bytes but only {len(packet) - 4} arrived"
        )
    return message_id, memoryview(packet)[_HEADER.size : _HEADER.size + size]


def frame_number(payload: bytes | memoryview) -> int | None:
    """The frame number of a frame-of-data payload (its first field), ``None`` if it is too short."""
    return _FRAME_NUMBER.unpack_from(payload, 0)[0] if len(payload) >= _FRAME_NUMBER.size else None


def parse_server_info(payload: bytes | memoryview) -> ServerInfo:
    """The server info payload (message 1)."""
    r = _Reader(payload, "server info")
    if r.end < _NAME_BYTES + 8:
        raise r.fail("truncated")
    name = bytes(payload[:_NAME_BYTES]).split(b"\0", 1)[0].decode("utf-8", errors="replace")
    r.skip(_NAME_BYTES)
    app = r.take(struct.Struct("<4B"))
    nn = r.take(struct.Struct("<4B"))
    _check_version((nn[0], nn[1]))
    freq, data_port, multicast, *group = r.take(_SERVER_TAIL)
    if freq < MIN_CLOCK_FREQUENCY_HZ:
        raise r.fail(f"clock frequency {freq} Hz (a Motive clock ticks at least {MIN_CLOCK_FREQUENCY_HZ} Hz)")
    return ServerInfo(name, app, nn, freq, data_port, bool(multicast), ".".join(map(str, group)))


def _read_rb_def(r: _Reader, version: Version) -> RigidBodyDef:
    name = r.string()
    rb_id, parent = r.take(struct.Struct("<ii"))
    offset = r.take(_VEC3)
    orientation = r.take(_VEC4) if version >= (4, 2) else (0.0, 0.0, 0.0, 1.0)
    n = r.count(16, "rigid body marker")
    positions = tuple(r.take(_VEC3) for _ in range(n))
    labels = tuple(r.int32() for _ in range(n))
    names = tuple(r.string() for _ in range(n)) if version >= (4, 0) else ()
    return RigidBodyDef(name, rb_id, parent, offset, orientation, positions, labels, names)


def _skip_force_plate_def(r: _Reader) -> None:
    r.int32()
    r.string()
    r.skip(4 * (2 + 3 + 144 + 12 + 2))  # width, length, origin, 12x12 calibration, 4 corners, types
    for _ in range(r.count(1, "force plate channel")):
        r.string()


def _skip_device_def(r: _Reader) -> None:
    r.int32()
    r.string()
    r.string()
    r.skip(8)  # device type, channel data type
    for _ in range(r.count(1, "device channel")):
        r.string()


def _skip_asset_def(r: _Reader, version: Version) -> None:
    r.string()
    r.skip(8)  # asset type, id
    for _ in range(r.count(20, "asset rigid body")):
        _read_rb_def(r, version)
    for _ in range(r.count(30, "asset marker")):
        r.string()
        r.skip(4 + 12 + 4 + 2)


def parse_model_defs(payload: bytes | memoryview, version: Version) -> ModelDefs:
    """The model-definition payload (message 5) of a server speaking NatNet ``version``."""
    _check_version(version)
    r = _Reader(payload, "model definitions")
    marker_sets: list[MarkerSetDef] = []
    rigid_bodies: list[RigidBodyDef] = []
    skeletons: list[SkeletonDef] = []
    skipped = 0
    sized = version >= (4, 1)
    for _ in range(r.count(4, "dataset")):
        kind = r.int32()
        size = r.count(0, "dataset size") if sized else -1
        start = r.pos
        if kind == DatasetType.MARKER_SET:
            name = r.string()
            marker_sets.append(MarkerSetDef(name, tuple(r.string() for _ in range(r.count(1, "marker")))))
        elif kind == DatasetType.RIGID_BODY:
            rigid_bodies.append(_read_rb_def(r, version))
        elif kind == DatasetType.SKELETON:
            name = r.string()
            sk_id = r.int32()
            bones = tuple(_read_rb_def(r, version) for _ in range(r.count(20, "bone")))
            skeletons.append(SkeletonDef(name, sk_id, bones))
        elif sized:
            r.skip(size)  # a type we do not use: its size tells us how far to jump
            skipped += 1
        elif kind == DatasetType.FORCE_PLATE:
            _skip_force_plate_def(r)
            skipped += 1
        elif kind == DatasetType.DEVICE:
            _skip_device_def(r)
            skipped += 1
        elif kind == DatasetType.CAMERA:
            r.string()
            r.skip(28)
            skipped += 1
        elif kind == DatasetType.ASSET:
            _skip_asset_def(r, version)
            skipped += 1
        else:
            raise r.fail(f"unknown dataset type {kind} in a NatNet {version[0]}.{version[1]} packet")
        if sized and r.pos - start != size:
            raise r.fail(f"dataset of type {kind} declares {size} bytes but holds {r.pos - start}")
    return ModelDefs(tuple(marker_sets), tuple(rigid_bodies), tuple(skeletons), skipped)


def _read_rigid_bodies(r: _Reader, n: int) -> tuple[RigidBodyData, ...]:
    out = []
    for _ in range(n):
        rb_id, x, y, z, qx, qy, qz, qw, err, params = r.take(_RIGID_BODY)
        out.append(RigidBodyData(rb_id, (x, y, z), (qx, qy, qz, qw), err, params))
    return tuple(out)


def _read_labeled(r: _Reader, n: int) -> tuple[LabeledMarker, ...]:
    out = []
    for _ in range(n):
        m_id, x, y, z, size, params, residual = r.take(_LABELED)
        out.append(LabeledMarker(m_id, (x, y, z), size, params, residual))
    return tuple(out)


def _read_analog(r: _Reader, n: int) -> tuple[AnalogData, ...]:
    out = []
    for _ in range(n):
        a_id = r.int32()
        channels = []
        for _ in range(r.count(4, "channel")):
            k = r.count(4, "sample")
            channels.append(r.take(struct.Struct(f"<{k}f")))
        out.append(AnalogData(a_id, tuple(channels)))
    return tuple(out)


def _read_section(r: _Reader, name: str, sized: bool, sizes: dict[str, int]):
    n = r.count(_MIN_ITEM_BYTES[name], name)
    size = r.count(0, f"{name} size") if sized else -1
    start = r.pos
    if name == "marker_sets":
        value: tuple = tuple(
            (r.string(), tuple(r.take(_VEC3) for _ in range(r.count(12, "marker")))) for _ in range(n)
        )
    elif name == "unlabeled_markers":
        value = tuple(r.take(_VEC3) for _ in range(n))
    elif name == "rigid_bodies":
        value = _read_rigid_bodies(r, n)
    elif name == "skeletons":
        value = tuple(Skeleton(r.int32(), _read_rigid_bodies(r, r.count(38, "bone"))) for _ in range(n))
    elif name == "assets":
        value = tuple(
            Asset(
                r.int32(),
                _read_rigid_bodies(r, r.count(38, "asset rigid body")),
                _read_labeled(r, r.count(26, "asset marker")),
            )
            for _ in range(n)
        )
    elif name == "labeled_markers":
        value = _read_labeled(r, n)
    else:
        value = _read_analog(r, n)
    if sized:
        if r.pos - start != size:
            raise r.fail(f"section {name} declares {size} bytes but holds {r.pos - start}")
        sizes[name] = size
    return value


def parse_frame(payload: bytes | memoryview, version: Version) -> FrameOfData:
    """The frame-of-data payload (message 7) of a server speaking NatNet ``version``."""
    _check_version(version)
    r = _Reader(payload, "frame of data")
    frame_number = r.int32()
    sized = version >= (4, 1)
    sizes: dict[str, int] = {}
    values = {
        name: _read_section(r, name, sized, sizes)
        for name in _SECTIONS
        if name != "assets" or version >= (4, 1)
    }
    timecode, timecode_sub, timestamp, mid, received, transmit = r.take(_SUFFIX)
    prec_s, prec_frac = r.take(_PRECISION) if sized else (0, 0)
    params = r.take(_U16)[0]
    return FrameOfData(
        frame_number,
        timecode=timecode,
        timecode_sub=timecode_sub,
        timestamp=timestamp,
        stamp_camera_mid_exposure=mid,
        stamp_data_received=received,
        stamp_transmit=transmit,
        precision_timestamp_s=prec_s,
        precision_timestamp_frac=prec_frac,
        params=params,
        sections=sizes,
        **values,
    )


def parse_request(payload: bytes | memoryview) -> str:
    """The text of a client request (connect, request, ...): up to the first NUL, possibly empty."""
    return bytes(payload).split(b"\0", 1)[0].decode("utf-8", errors="replace")


# --- writing --------------------------------------------------------------------------------------------


def pack_message(message_id: int, payload: bytes = b"") -> bytes:
    """A datagram: header + payload."""
    if len(payload) > MAX_PACKET_BYTES - _HEADER.size:
        raise ValueError(f"NatNet payload of {len(payload)} bytes does not fit one UDP datagram")
    return _HEADER.pack(int(message_id), len(payload)) + payload


def pack_request(message_id: int, text: str = "") -> bytes:
    """A client request (connect, keep-alive, request model def, command) with a NUL-terminated text."""
    return pack_message(message_id, text.encode() + b"\0")


def pack_server_info(info: ServerInfo) -> bytes:
    """The server info datagram (message 1)."""
    name = info.app_name.encode()[: _NAME_BYTES - 1].ljust(_NAME_BYTES, b"\0")
    group = [int(part) for part in info.multicast_group.split(".")]
    payload = (
        name
        + bytes(info.app_version)
        + bytes(info.natnet_version)
        + _SERVER_TAIL.pack(info.clock_frequency_hz, info.data_port, int(info.multicast), *group)
    )
    return pack_message(MessageId.SERVER_INFO, payload)


def _cstr(text: str) -> bytes:
    return text.encode() + b"\0"


def _pack_rb_def(rb: RigidBodyDef, version: Version) -> bytes:
    out = [_cstr(rb.name), struct.pack("<ii", rb.id, rb.parent_id), _VEC3.pack(*rb.offset)]
    if version >= (4, 2):
        out.append(_VEC4.pack(*rb.orientation))
    out.append(_I32.pack(len(rb.marker_positions)))
    out += [_VEC3.pack(*p) for p in rb.marker_positions]
    labels = rb.marker_labels or tuple(range(1, len(rb.marker_positions) + 1))
    out += [_I32.pack(label) for label in labels]
    if version >= (4, 0):
        names = rb.marker_names or tuple(f"{rb.name}_{i + 1}" for i in range(len(rb.marker_positions)))
        out += [_cstr(n) for n in names]
    return b"".join(out)


def pack_model_defs(defs: ModelDefs, version: Version) -> bytes:
    """The model-definition datagram (message 5) in NatNet ``version``."""
    _check_version(version)
    datasets: list[tuple[int, bytes]] = []
    for ms in defs.marker_sets:
        body = _cstr(ms.name) + _I32.pack(len(ms.marker_names)) + b"".join(map(_cstr, ms.marker_names))
        datasets.append((DatasetType.MARKER_SET, body))
    datasets += [(DatasetType.RIGID_BODY, _pack_rb_def(rb, version)) for rb in defs.rigid_bodies]
    for sk in defs.skeletons:
        bones = b"".join(_pack_rb_def(rb, version) for rb in sk.rigid_bodies)
        head = _cstr(sk.name) + struct.pack("<ii", sk.id, len(sk.rigid_bodies))
        datasets.append((DatasetType.SKELETON, head + bones))
    out = [_I32.pack(len(datasets))]
    for kind, body in datasets:
        out.append(_I32.pack(kind))
        if version >= (4, 1):
            out.append(_I32.pack(len(body)))
        out.append(body)
    return pack_message(MessageId.MODEL_DEF, b"".join(out))


def _pack_rigid_bodies(bodies: tuple[RigidBodyData, ...]) -> bytes:
    return b"".join(
        _RIGID_BODY.pack(rb.id, *rb.position, *rb.orientation, rb.mean_error, rb.params) for rb in bodies
    )


def _pack_labeled(markers: tuple[LabeledMarker, ...]) -> bytes:
    return b"".join(_LABELED.pack(m.id, *m.position, m.size, m.params, m.residual) for m in markers)


def _pack_analog(items: tuple[AnalogData, ...]) -> bytes:
    out = []
    for a in items:
        out.append(struct.pack("<ii", a.id, len(a.channels)))
        out += [_I32.pack(len(ch)) + struct.pack(f"<{len(ch)}f", *ch) for ch in a.channels]
    return b"".join(out)


def _pack_section(frame: FrameOfData, name: str) -> tuple[int, bytes]:
    items = getattr(frame, name)
    if name == "marker_sets":
        body = b"".join(
            _cstr(ms) + _I32.pack(len(pts)) + b"".join(_VEC3.pack(*p) for p in pts) for ms, pts in items
        )
    elif name == "unlabeled_markers":
        body = b"".join(_VEC3.pack(*p) for p in items)
    elif name == "rigid_bodies":
        body = _pack_rigid_bodies(items)
    elif name == "skeletons":
        body = b"".join(
            struct.pack("<ii", s.id, len(s.rigid_bodies)) + _pack_rigid_bodies(s.rigid_bodies) for s in items
        )
    elif name == "assets":
        body = b"".join(
            struct.pack("<ii", a.id, len(a.rigid_bodies))
            + _pack_rigid_bodies(a.rigid_bodies)
            + _I32.pack(len(a.markers))
            + _pack_labeled(a.markers)
            for a in items
        )
    elif name == "labeled_markers":
        body = _pack_labeled(items)
    else:
        body = _pack_analog(items)
    return len(items), body


def pack_frame(frame: FrameOfData, version: Version) -> bytes:
    """The frame-of-data datagram (message 7) in NatNet ``version``."""
    _check_version(version)
    out = [_I32.pack(frame.frame_number)]
    for name in _SECTIONS:
        if name == "assets" and version < (4, 1):
            continue
        n, body = _pack_section(frame, name)
        out.append(_I32.pack(n))
        if version >= (4, 1):
            out.append(_I32.pack(len(body)))
        out.append(body)
    out.append(
        _SUFFIX.pack(
            frame.timecode,
            frame.timecode_sub,
            frame.timestamp,
            frame.stamp_camera_mid_exposure,
            frame.stamp_data_received,
            frame.stamp_transmit,
        )
    )
    if version >= (4, 1):
        out.append(_PRECISION.pack(frame.precision_timestamp_s, frame.precision_timestamp_frac))
    out.append(_U16.pack(frame.params))
    return pack_message(MessageId.FRAME_OF_DATA, b"".join(out))


def pack_response(value: int = 0) -> bytes:
    """A response (message 3) carrying an ``int32`` result, as Motive answers most commands."""
    return pack_message(MessageId.RESPONSE, _I32.pack(value))
