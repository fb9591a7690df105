"""Pack/parse round trips for every supported NatNet version, checked against the PyPI `natnet` parser."""

from __future__ import annotations

import struct

import natnet
import numpy as np
import pytest

from hardware.natnet import protocol as nn

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)]


def _rb(rb_id: int, seed: int, params: int = 1) -> nn.RigidBodyData:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    # float32 values, so that what we pack is exactly what comes back
    pos = tuple(float(np.float32(v)) for v in rng.uniform(-2, 2, 3))
    quat = tuple(float(np.float32(v)) for v in q)
    return nn.RigidBodyData(rb_id, pos, quat, float(np.float32(0.00025)), params)


def _full_frame(version: tuple[int, int]) -> nn.FrameOfData:
    """A frame with every section populated (assets only from 4.1, precision time only in 4.1+)."""
    sized = version >= (4, 1)
    return nn.FrameOfData(
        frame_number=4242,
        rigid_bodies=(_rb(1, 1), _rb(2, 2, params=0), _rb(7, 3)),
        marker_sets=(("sensor", ((0.5, 1.0, 1.5), (0.25, 0.5, 0.75))), ("all", ())),
        unlabeled_markers=((1.0, 2.0, 3.0),),
        skeletons=(nn.Skeleton(9, (_rb(90, 4), _rb(91, 5))),),
        assets=(nn.Asset(3, (_rb(30, 6),), (nn.LabeledMarker(31, (0.5, 0.5, 0.5), 0.5, 2, 0.25),)),)
        if sized
        else (),
        labeled_markers=(nn.LabeledMarker((1 << 16) | 2, (0.125, 0.25, 0.5), 0.015625, 4, 0.5),),
        force_plates=(nn.AnalogData(1, ((1.0, 2.0), (3.0,))),),
        devices=(nn.AnalogData(2, ((0.5,),)),),
        timecode=123,
        timecode_sub=7,
        timestamp=12.345678901,
        stamp_camera_mid_exposure=10**12,
        stamp_data_received=10**12 + 25_000,
        stamp_transmit=10**12 + 31_000,
        precision_timestamp_s=1_700_000_000 if sized else 0,
        precision_timestamp_frac=2**31 if sized else 0,
        params=0b10,
    )


@pytest.mark.parametrize("version", VERSIONS)
def test_frame_round_trip_every_version(version: tuple[int, int]) -> None:
    frame = _full_frame(version)
    message_id, payload = nn.parse_header(nn.pack_frame(frame, version))
    assert message_id == nn.MessageId.FRAME_OF_DATA
    back = nn.parse_frame(payload, version)
    assert back == frame
    assert back.rigid_bodies[0].tracking_valid and not back.rigid_bodies[1].tracking_valid
    assert back.models_changed and not back.is_recording
    if version >= (4, 1):
        assert back.precision_timestamp == pytest.approx(1_700_000_000.5)
        # 4.1 byte sizes: the rigid body section of three bodies is 3 x 38 bytes
        assert back.sections["rigid_bodies"] == 3 * 38
        assert set(back.sections) == {
            "marker_sets",
            "unlabeled_markers",
            "rigid_bodies",
            "skeletons",
            "assets",
            "labeled_markers",
            "force_plates",
            "devices",
        }
    else:
        assert back.precision_timestamp is None and back.sections == {}


@pytest.mark.parametrize("version", VERSIONS)
def test_frame_is_parsed_by_the_natnet_package(version: tuple[int, int]) -> None:
    """A second opinion: the third-party parser reads the same rigid bodies from our bytes."""
    frame = _full_frame(version)
    buf = natnet.PacketBuffer(nn.pack_frame(frame, version))
    buf.pointer = 4
    theirs = natnet.DataFrame.read_from_buffer(buf, natnet.Version(*version))
    assert theirs.prefix.frame_number == frame.frame_number
    for ours, other in zip(frame.rigid_bodies, theirs.rigid_bodies, strict=True):
        assert other.id_num == ours.id
        assert other.pos == pytest.approx(ours.position)
        assert other.rot == pytest.approx(ours.orientation)
        assert other.tracking_valid == ours.tracking_valid
    assert theirs.labeled_markers[0].pos == pytest.approx(frame.labeled_markers[0].position)
    assert theirs.suffix.stamp_camera_mid_exposure == frame.stamp_camera_mid_exposure
    assert theirs.suffix.stamp_transmit == frame.stamp_transmit
    if version < (4, 1):  # from 4.1 it reads the precision timestamp as the params (its known gap)
        assert theirs.suffix.tracked_models_changed


def _defs() -> nn.ModelDefs:
    return nn.ModelDefs(
        marker_sets=(nn.MarkerSetDef("sensor", ("sensor_1", "sensor_2")),),
        rigid_bodies=(
            nn.RigidBodyDef(
                "sensor", 1, -1, (0.0, 0.5, 0.0), (0.0, 0.0, 0.5, 0.5), ((0.25, 0.0, 0.0),), (1,), ("m1",)
            ),
            nn.RigidBodyDef("usb_plug", 2),
        ),
        skeletons=(nn.SkeletonDef("arm", 5, (nn.RigidBodyDef("hand", 51, 5),)),),
    )


@pytest.mark.parametrize("version", VERSIONS)
def test_model_defs_round_trip_and_names(version: tuple[int, int]) -> None:
    defs = _defs()
    _, payload = nn.parse_header(nn.pack_model_defs(defs, version))
    back = nn.parse_model_defs(payload, version)
    assert back.rigid_body_ids() == {"sensor": 1, "usb_plug": 2}
    assert back.marker_sets == defs.marker_sets
    sensor = back.rigid_bodies[0]
    assert sensor.offset == (0.0, 0.5, 0.0) and sensor.marker_positions == ((0.25, 0.0, 0.0),)
    assert sensor.orientation == ((0.0, 0.0, 0.5, 0.5) if version >= (4, 2) else (0.0, 0.0, 0.0, 1.0))
    assert sensor.marker_names == (("m1",) if version >= (4, 0) else ())
    assert back.skeletons[0].rigid_bodies[0].name == "hand"
    buf = natnet.PacketBuffer(nn.pack_model_defs(defs, version))
    buf.pointer = 4
    theirs = natnet.DataDescriptions.read_from_buffer(buf, natnet.Version(*version))
    assert [rb.name for rb in theirs.rigid_bodies] == ["sensor", "usb_plug"]


def test_model_defs_41_skip_unknown_dataset_types_by_size() -> None:
    """From 4.1 a dataset we do not use (a camera, type 5) is skipped by its declared size."""
    _, payload = nn.parse_header(nn.pack_model_defs(_defs(), (4, 1)))
    camera = b"cam1\0" + struct.pack("<7f", 1, 2, 3, 0, 0, 0, 1)
    extra = struct.pack("<ii", nn.DatasetType.CAMERA, len(camera)) + camera
    count = struct.unpack_from("<i", payload)[0]
    patched = struct.pack("<i", count + 1) + bytes(payload[4:]) + extra
    back = nn.parse_model_defs(patched, (4, 1))
    assert back.skipped == 1 and back.rigid_body_ids() == {"sensor": 1, "usb_plug": 2}
    # ... and before 4.1 the camera's layout is known, so it is skipped too
    _, old = nn.parse_header(nn.pack_model_defs(_defs(), (3, 1)))
    patched = struct.pack("<i", count + 1) + bytes(old[4:]) + struct.pack("<i", 5) + camera
    assert nn.parse_model_defs(patched, (3, 1)).skipped == 1


def test_server_info_round_trip_with_clock_frequency() -> None:
    info = nn.ServerInfo("Motive", (3, 1, 2, 0), (4, 2, 0, 0), 3_579_545, 1511, True, "239.255.42.99")
    message_id, payload = nn.parse_header(nn.pack_server_info(info))
    assert message_id == nn.MessageId.SERVER_INFO
    back = nn.parse_server_info(payload)
    assert back == info and back.version == (4, 2) and back.clock_frequency_hz == 3_579_545
    buf = natnet.PacketBuffer(nn.pack_server_info(info))
    buf.pointer = 4
    assert natnet.ServerInfo.read_from_buffer(buf, None).application_name == "Motive"


def test_old_and_future_major_versions_are_refused_clearly() -> None:
    info = nn.ServerInfo(natnet_version=(2, 10, 0, 0))
    _, payload = nn.parse_header(nn.pack_server_info(info))
    with pytest.raises(nn.MalformedPacket, match=r"NatNet 2\.10 is not supported"):
        nn.parse_server_info(payload)
    with pytest.raises(nn.MalformedPacket, match="not supported"):
        nn.parse_frame(b"\0" * 100, (5, 0))


def test_header_errors_say_what_is_wrong() -> None:
    with pytest.raises(nn.MalformedPacket, match="shorter than the 4-byte header"):
        nn.parse_header(b"\x07")
    with pytest.raises(nn.MalformedPacket, match="declares 100 payload bytes but only 2 arrived"):
        nn.parse_header(struct.pack("<HH", 7, 100) + b"ab")
    packet = nn.pack_frame(_full_frame((4, 1)), (4, 1))
    with pytest.raises(nn.MalformedPacket, match="frame of data: truncated"):
        nn.parse_frame(nn.parse_header(packet)[1][:-1], (4, 1))


def test_inconsistent_41_section_size_is_malformed() -> None:
    packet = bytearray(nn.pack_frame(_full_frame((4, 1)), (4, 1)))
    # marker-set section: frame number (4) then count (4) then size (4), right after the header
    struct.pack_into("<i", packet, 4 + 8, struct.unpack_from("<i", packet, 4 + 8)[0] + 1)
    with pytest.raises(nn.MalformedPacket, match="section marker_sets declares"):
        nn.parse_frame(nn.parse_header(bytes(packet))[1], (4, 1))


def test_requests_and_responses() -> None:
    message_id, payload = nn.parse_header(nn.pack_request(nn.MessageId.CONNECT, "Ping"))
    assert message_id == nn.MessageId.CONNECT and nn.parse_request(payload) == "Ping"
    assert nn.parse_header(nn.pack_response(0)) == (nn.MessageId.RESPONSE, memoryview(b"\0\0\0\0"))
    with pytest.raises(ValueError, match="does not fit one UDP datagram"):
        nn.pack_message(nn.MessageId.MESSAGE_STRING, b"x" * 70_000)
