"""The real GelSight Mini driver against a fake sysfs tree and a fake V4L2 capture (real MJPG frames)."""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np
import pytest
from hardware_fakes import FakeCapture, FakeControls, FakeSysfs, make_fake_v4l2_ctl, mini_jpeg
from pydantic import ValidationError

from hardware.errors import DeviceDisconnected, DeviceNotFound, ReadTimeout
from hardware.gelsight import (
    FrameDecodeError,
    GelSightConfig,
    GelSightMini,
    V4L2Controls,
    choose_reduction,
    crop_fraction,
    decode_frame,
    find_gelsight_cameras,
    jpeg_size,
    process_image,
    select_camera,
)
from hardware.sensor import find_sensors, open_sensor


def _rig(fake_sysfs: FakeSysfs) -> FakeSysfs:
    fake_sysfs.add_node(0, "Integrated Camera: Integrated C", 0, "usb-Chicony_Integrated_Camera-video-index0")
    fake_sysfs.add_node(1, "Integrated Camera: Integrated C", 1)
    fake_sysfs.add_mini(2, "2G3K-V8RN")
    fake_sysfs.add_mini(4, "2BKR-PJ8R")
    return fake_sysfs


def _mini(fake_sysfs: FakeSysfs, capture: FakeCapture, serial: str = "2BKR-PJ8R", **options) -> GelSightMini:
    opened: list[tuple] = []

    def factory(index, api):
        opened.append((index, api))
        return capture

    mini = GelSightMini(
        serial,
        sysfs_root=fake_sysfs.sysfs,
        by_id_root=fake_sysfs.by_id,
        dev_root=fake_sysfs.dev,
        capture_factory=factory,
        controls_factory=FakeControls,
        reconnect_delay_s=0.05,
        **options,
    )
    mini.opened = opened  # type: ignore[attr-defined]
    return mini


def test_finds_video_nodes_not_metadata_and_picks_by_serial(fake_sysfs: FakeSysfs) -> None:
    _rig(fake_sysfs)
    cams = find_gelsight_cameras(
        sysfs_root=fake_sysfs.sysfs, by_id_root=fake_sysfs.by_id, dev_root=fake_sysfs.dev
    )
    assert [c.number for c in cams] == [0, 2, 4]  # index-1 (metadata) nodes are left out
    assert [c.is_gelsight for c in cams] == [False, True, True]
    assert cams[1].serial == "R0B 2G3K-V8RN" and cams[1].by_id.endswith("index0")
    roots = {"sysfs_root": fake_sysfs.sysfs, "by_id_root": fake_sysfs.by_id, "dev_root": fake_sysfs.dev}
    for spelling in ("2G3K-V8RN", "2g3kv8rn", "R0B 2G3K-V8RN"):
        assert select_camera(spelling, **roots).number == 2
    assert select_camera("PJ8R", **roots).number == 4


def test_missing_sensor_error_lists_the_cameras_found(fake_sysfs: FakeSysfs) -> None:
    _rig(fake_sysfs)
    roots = {"sysfs_root": fake_sysfs.sysfs, "by_id_root": fake_sysfs.by_id, "dev_root": fake_sysfs.dev}
    with pytest.raises(DeviceNotFound) as err:
        select_camera("ZZZZ-0000", **roots)
    msg = str(err.value)
    assert "ZZZZ-0000" in msg and "Integrated Camera" in msg and "2G3K-V8RN" in msg and "2BKR-PJ8R" in msg
    with pytest.raises(DeviceNotFound, match="2 GelSight Minis match"):
        select_camera(None, **roots)  # two units: the user must name one


def test_no_cameras_at_all(tmp_path) -> None:
    with pytest.raises(DeviceNotFound, match="no video capture devices at all"):
        select_camera(None, sysfs_root=tmp_path / "nothing")
    assert [s.kind for s in find_sensors(sysfs_root=str(tmp_path / "nothing"))] == ["sim"]


def test_find_sensors_lists_minis_and_sim(fake_sysfs: FakeSysfs) -> None:
    _rig(fake_sysfs)
    found = find_sensors(sysfs_root=str(fake_sysfs.sysfs), by_id_root=str(fake_sysfs.by_id))
    assert [s.spec for s in found] == ["gelsight:2G3K-V8RN", "gelsight:2BKR-PJ8R", "sim"]


def test_decode_reduced_matches_full_decode() -> None:
    data = mini_jpeg(0)
    assert jpeg_size(np.frombuffer(data, np.uint8)) == (3280, 2464) and 0.7e6 < len(data) < 1.5e6  # ~1 MB
    reduced = decode_frame(data)  # 1/4-scale DCT decode
    full = process_image(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
    assert reduced.shape == (240, 320, 3) and reduced.dtype == np.uint8
    assert np.abs(reduced.astype(int) - full.astype(int)).mean() < 4.0
    # The crop profiles see different parts of the gel.
    assert np.abs(decode_frame(data, crop="sdk2025").astype(int) - reduced.astype(int)).mean() > 1.0
    assert choose_reduction(3280, 2464, "1/7") == 4 and choose_reduction(640, 480, "1/7") == 1


def test_bad_crop_and_bad_bytes_are_clear_errors() -> None:
    assert crop_fraction("1/7") == pytest.approx(1 / 7) and crop_fraction("sdk2025") == 0.15
    with pytest.raises(ValueError, match="crop 'wide'"):
        crop_fraction("wide")
    with pytest.raises(ValueError, match=r"\[0, 0.5\)"):
        crop_fraction("0.6")
    with pytest.raises(ValidationError, match="reduction must be one of"):
        GelSightConfig(reduction=3)
    with pytest.raises(ValidationError, match="crop 'wide'"):
        open_sensor("gelsight", crop="wide")
    with pytest.raises(FrameDecodeError, match="not a JPEG"):
        decode_frame(b"\x00\x01garbage")
    with pytest.raises(FrameDecodeError, match="did not decode"):
        decode_frame(mini_jpeg(0)[:2000])  # a truncated USB transfer


def test_capture_frames_settings_and_timestamps(fake_sysfs: FakeSysfs) -> None:
    _rig(fake_sysfs)
    cap = FakeCapture([mini_jpeg(0), mini_jpeg(1)])
    FakeControls.applied.clear()
    with _mini(fake_sysfs, cap) as mini:
        before = time.time()
        frame = mini.read(timeout_ms=3000)
        second = mini.read(timeout_ms=3000)
        info = mini.info
    assert mini.opened == [(4, cv2.CAP_V4L2)]  # the video node of the named unit
    assert frame.image.shape == (240, 320, 3) and frame.image.dtype == np.uint8
    assert second.index > frame.index and second.timestamp > frame.timestamp >= before - 1.0
    assert cap.props[cv2.CAP_PROP_BUFFERSIZE] == 1 and cap.props[cv2.CAP_PROP_CONVERT_RGB] == 0
    assert cap.grabs >= 5 + 2  # flushed frames, then the frames read
    assert FakeControls.applied[0] == {
        "auto_exposure": 1,
        "exposure": 180,
        "auto_white_balance": 0,
        "white_balance": 4500,
        "gain": 0,
    }
    assert info.settings["exposure"] == 180 and info.settings["white_balance"] == 4500
    assert info.serial == "R0B 2BKR-PJ8R" and info.spec == "gelsight:2BKR-PJ8R" and cap.released
    # The frame is the shared decode path's output for one of the served frames.
    assert any(np.array_equal(frame.image, decode_frame(mini_jpeg(s))) for s in (0, 1))


def test_ignored_setting_is_recorded(fake_sysfs: FakeSysfs, caplog) -> None:
    _rig(fake_sysfs)
    cap = FakeCapture([mini_jpeg(0), mini_jpeg(1)])
    mini = _mini(fake_sysfs, cap)
    mini._controls_factory = lambda dev: FakeControls(dev, ignore=("exposure",))
    with caplog.at_level(logging.WARNING), mini:
        mini.read(timeout_ms=3000)
    assert mini.info.settings["ignored"] == ["exposure"] and "ignored settings" in caplog.text


def test_unplugged_mid_read_gives_device_disconnected(fake_sysfs: FakeSysfs, caplog) -> None:
    _rig(fake_sysfs)
    cap = FakeCapture([mini_jpeg(0), mini_jpeg(1)])
    mini = _mini(fake_sysfs, cap, reconnect_attempts=2)
    with caplog.at_level(logging.WARNING), mini:
        mini.read(timeout_ms=3000)
        fake_sysfs.remove(4)  # the cable is pulled: the node vanishes and grabs fail
        fake_sysfs.remove(5)
        cap.fail.set()
        with pytest.raises(DeviceDisconnected, match="2 reconnect attempts failed"):
            for _ in range(50):
                mini.read(timeout_ms=3000)
        assert not mini.is_connected
    assert "reconnecting (attempt 1/2)" in caplog.text and "device node is gone" in caplog.text
    assert mini.stats().errors == 1


def test_transient_failure_reconnects_and_says_so(fake_sysfs: FakeSysfs, caplog) -> None:
    _rig(fake_sysfs)
    cap = FakeCapture([mini_jpeg(0), mini_jpeg(1)])
    mini = _mini(fake_sysfs, cap)
    with caplog.at_level(logging.WARNING), mini:
        first = mini.read(timeout_ms=3000)
        cap.fail.set()  # a read time-out storm...
        time.sleep(0.1)
        cap.fail.clear()  # ...that ends: the reopen works
        deadline = time.monotonic() + 5
        while mini.stats().reconnects == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        after = mini.read(timeout_ms=3000)
    assert mini.stats().reconnects == 1 and after.index > first.index
    assert "grab failed" in caplog.text and "reconnected after ReadTimeout" in caplog.text


def test_frozen_stream_is_detected(fake_sysfs: FakeSysfs, caplog) -> None:
    _rig(fake_sysfs)
    cap = FakeCapture([mini_jpeg(0), mini_jpeg(1)])
    cap.frozen = True  # the driver keeps handing out the same buffer
    mini = _mini(fake_sysfs, cap, frozen_after_s=0.3, reconnect_attempts=1)
    frozen = pytest.raises(DeviceDisconnected, match=r"failed 2 times in 30 s.*FrozenStream")
    with caplog.at_level(logging.WARNING), mini, frozen:
        for _ in range(100):
            mini.read(timeout_ms=3000)
    assert "the stream is frozen" in caplog.text


def test_corrupt_frame_is_skipped(fake_sysfs: FakeSysfs, caplog) -> None:
    _rig(fake_sysfs)
    cap = FakeCapture([mini_jpeg(0), mini_jpeg(0)[:3000], mini_jpeg(1)])
    with caplog.at_level(logging.WARNING), _mini(fake_sysfs, cap) as mini:
        for _ in range(4):
            mini.read(timeout_ms=3000)
        assert mini.corrupt_frames >= 1 and mini.stats().reconnects == 0
    assert "skipped a corrupt frame" in caplog.text


def test_open_sensor_gelsight_spec_and_read_timeout(fake_sysfs: FakeSysfs) -> None:
    _rig(fake_sysfs)
    sensor = open_sensor("gelsight:2G3K-V8RN", sysfs_root=fake_sysfs.sysfs, by_id_root=fake_sysfs.by_id)
    assert isinstance(sensor, GelSightMini) and sensor.serial == "2G3K-V8RN"
    cap = FakeCapture([mini_jpeg(0), mini_jpeg(1)])
    with _mini(fake_sysfs, cap) as mini:
        mini.read(timeout_ms=5000)
        cap.period = 0.5  # the camera slows to 2 fps: slower than the read below waits
        mini.read(timeout_ms=5000)  # (a frame grabbed before the slow-down)
        with pytest.raises(ReadTimeout, match="no new frame within 50 ms"):
            mini.read(timeout_ms=50)


def test_v4l2_ctl_sets_reads_back_and_knows_old_control_names(fake_sysfs: FakeSysfs, tmp_path) -> None:
    exe = make_fake_v4l2_ctl(tmp_path)  # a real subprocess, with the names of kernels before 5.x
    controls = V4L2Controls("/dev/video4", executable=exe)
    assert controls.available and "exposure_absolute" in controls.names()
    wanted = {"auto_exposure": 1, "exposure": 180, "auto_white_balance": 0, "white_balance": 4500, "gain": 0}
    assert controls.apply(wanted) == {**wanted, "white_balance": 4000}  # clamped by the camera
    _rig(fake_sysfs)
    mini = _mini(fake_sysfs, FakeCapture([mini_jpeg(0), mini_jpeg(1)]))
    mini._controls_factory = lambda dev: V4L2Controls(dev, executable=exe)
    with mini:
        mini.read(timeout_ms=3000)
    settings = mini.info.settings
    assert (
        settings["via"] == "v4l2-ctl"
        and settings["exposure"] == 180
        and settings["ignored"] == ["white_balance"]
    )


def test_without_v4l2_ctl_settings_go_through_opencv(fake_sysfs: FakeSysfs) -> None:
    _rig(fake_sysfs)
    cap = FakeCapture([mini_jpeg(0), mini_jpeg(1)])
    mini = _mini(fake_sysfs, cap, exposure=150, white_balance_k=None)
    missing = V4L2Controls("/dev/video4")
    missing.executable = None  # as on a machine without v4l-utils
    mini._controls_factory = lambda dev: missing
    with mini:
        mini.read(timeout_ms=3000)
    settings = mini.info.settings
    assert settings["via"] == "opencv" and settings["exposure"] == 150 and "white_balance" not in settings
    assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1 and cap.props[cv2.CAP_PROP_EXPOSURE] == 150
