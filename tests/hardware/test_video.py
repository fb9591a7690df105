"""``video:PATH`` replays real-size MJPG frames (a JPEG folder, an MJPG AVI) through the Mini's frame path."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hardware_fakes import mini_jpeg

from hardware.errors import DeviceNotFound
from hardware.gelsight import decode_frame
from hardware.sensor import open_sensor
from hardware.video import VideoSensor


@pytest.fixture
def jpeg_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):  # 3280x2464, about 1 MB each, as the Mini sends them
        (folder / f"frame_{i:04d}.jpg").write_bytes(mini_jpeg(i))
    (folder / "notes.txt").write_text("not a frame")
    return folder


def test_folder_replay_goes_through_the_mini_decode_path(jpeg_folder: Path) -> None:
    expected = [decode_frame(mini_jpeg(i)) for i in range(3)]
    sensor = open_sensor(f"video:{jpeg_folder}", rate_hz=10.0, loop=False)
    started = time.time()
    with sensor:
        frames = [sensor.read(timeout_ms=3000) for _ in range(3)]
        time.sleep(0.2)
        assert sensor.finished
        assert sensor.info.raw_size == (3280, 2464) and sensor.info.settings["frames"] == 3
    for frame, want in zip(frames, expected, strict=True):
        assert np.array_equal(frame.image, want)
    # Paced on a 10 Hz grid from connect (frame k no earlier than k/10 s), not as fast as it decodes
    # (~20 ms a frame); a late frame may be followed by an early one, so gaps alone prove nothing.
    offsets = np.array([f.timestamp - started for f in frames])
    assert np.all(offsets >= np.arange(3) / 10.0), offsets


def test_folder_replay_loops(jpeg_folder: Path) -> None:
    with VideoSensor(jpeg_folder, rate_hz=100.0, loop=True) as sensor:
        frames = [sensor.read(timeout_ms=3000) for _ in range(5)]
    assert np.array_equal(frames[3].image, frames[0].image)  # frame 3 is frame 0 again


def test_mjpg_video_file(tmp_path: Path) -> None:
    path = tmp_path / "press.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (1640, 1232))
    rng = np.random.default_rng(0)
    originals = []
    for i in range(4):
        img = np.full((1232, 1640, 3), 60 + 40 * i, np.uint8)
        img[300:900, 400:1200] = rng.integers(0, 255, 3, dtype=np.uint8)
        originals.append(img)
        writer.write(img)
    writer.release()
    with VideoSensor(path, loop=False) as sensor:
        frames = [sensor.read(timeout_ms=3000) for _ in range(4)]
        assert sensor.info.rate_hz == pytest.approx(20.0)
        assert sensor.info.settings["raw_mjpg"]  # MJPG packets took the reduced-size decode
    for frame, img in zip(frames, originals, strict=True):
        assert frame.image.shape == (240, 320, 3)
        # The centre of the frame (inside the crop) shows the patch colour.
        assert np.abs(frame.image[120, 160].astype(int) - img[616, 820].astype(int)).max() < 12


def test_stored_tactile_frames_replay_unchanged(tmp_path: Path) -> None:
    img = np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    with VideoSensor(tmp_path, rate_hz=50.0) as sensor:
        assert np.array_equal(sensor.read(timeout_ms=3000).image, img)


def test_missing_and_empty_paths(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFound, match="no such file or folder"):
        VideoSensor(tmp_path / "nope").connect()
    with pytest.raises(DeviceNotFound, match="has no images"):
        VideoSensor(tmp_path).connect()
    (tmp_path / "broken.avi").write_bytes(b"not a video")
    with pytest.raises(DeviceNotFound, match="cannot open"):
        VideoSensor(tmp_path / "broken.avi").connect()
    with pytest.raises(ValueError, match="rate_hz must be > 0"):
        VideoSensor(tmp_path, rate_hz=0)


def test_unreadable_file_is_skipped(jpeg_folder: Path, caplog) -> None:
    (jpeg_folder / "frame_0001.jpg").write_bytes(mini_jpeg(1)[:5000])  # truncated
    with VideoSensor(jpeg_folder, rate_hz=100.0, loop=False) as sensor:
        a = sensor.read(timeout_ms=3000)
        b = sensor.read(timeout_ms=3000)
    assert np.array_equal(b.image, decode_frame(mini_jpeg(2))) and a.index < b.index
    assert sensor.skipped == 1 and "skipped frame" in caplog.text


def test_crop_profile_says_none_for_frames_already_240x320(tmp_path: Path, jpeg_folder: Path) -> None:
    """Stored-size frames are taken as they are: the metadata must not claim a 1/7 crop."""
    small = tmp_path / "small"
    small.mkdir()
    for i in range(2):
        cv2.imwrite(str(small / f"{i}.png"), np.full((240, 320, 3), 40 * i, np.uint8))
    with open_sensor(f"video:{small}", rate_hz=10.0) as sensor:
        assert sensor.info.crop == "none (frames already 240x320)"
    with open_sensor(f"video:{jpeg_folder}", rate_hz=10.0) as sensor:  # full-size Mini frames are cropped
        assert sensor.info.crop == "1/7 per side"
