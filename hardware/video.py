"""``video:PATH``: replay a recorded video file or an image folder as if it were the GelSight Mini.

Frames go through the real sensor's frame path (:func:`hardware.gelsight.decode_frame`): JPEG files in a
folder and MJPG packets of a video file are decoded at reduced size, cropped and resized exactly as a
live Mini's frames are; other images (PNG, BMP, ...) and non-MJPG videos are decoded in full and then
cropped and resized the same way. Frames are paced at ``rate_hz`` (the file's own rate by default for
videos, 25 fps for folders) and stamped when they are released; ``loop=True`` replays forever. Frames
whose size is already 240x320 are taken as they are (no crop), so a folder of stored tactile frames
replays unchanged.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hardware.errors import DeviceDisconnected, DeviceNotFound, SensorSpecError
from hardware.gelsight import (
    NOMINAL_FPS,
    FrameDecodeError,
    crop_fraction,
    decode_frame,
    jpeg_size,
    process_image,
)
from hardware.markers import MarkerTracker
from hardware.sensor import SensorInfo, TactileFrame, TactileSensor
from unit_collect.core.conventions import TACTILE_SHAPE

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
_JPEG_SUFFIXES = (".jpg", ".jpeg")
_TACTILE_WH = (TACTILE_SHAPE[1], TACTILE_SHAPE[0])


def _image_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` of an image file (a JPEG's from its header), ``None`` if it does not read."""
    data = np.fromfile(path, np.uint8)
    if path.suffix.lower() in _JPEG_SUFFIXES:
        return jpeg_size(data[:65536])
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    return (image.shape[1], image.shape[0]) if image is not None else None


class VideoSensor(TactileSensor):
    """Replays ``path`` (a video file or a folder of images, sorted by name) through the frame path."""

    def __init__(
        self,
        path: str | Path,
        *,
        rate_hz: float | None = None,
        loop: bool = True,
        crop: str = "1/7",
        reduction: int | None = None,
        markers: bool = False,
    ) -> None:
        super().__init__(reconnect_attempts=1, reconnect_delay_s=0.0)
        self.path = Path(path).expanduser()
        crop_fraction(crop)  # validate early
        if rate_hz is not None and rate_hz <= 0:
            raise ValueError(f"video:{path}: rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = rate_hz
        self.loop = loop
        self.crop = crop
        self.reduction = reduction
        self.finished = False  # True once a non-looping replay has delivered its last frame
        self.skipped = 0  # unreadable files/packets
        self._tracker = MarkerTracker() if markers else None
        self._files: list[Path] = []
        self._cap: Any = None
        self._raw_packets = False
        self._pos = 0
        self._next_time = 0.0
        self._rate = rate_hz or NOMINAL_FPS
        self._size: tuple[int, int] | None = None

    @property
    def info(self) -> SensorInfo:
        """The replayed path, crop and rate."""
        return SensorInfo(
            spec=f"video:{self.path}",
            kind="video",
            name=f"replay of {self.path.name}",
            serial="video",
            device=str(self.path),
            raw_size=self._size,
            # Frames already 240x320 (stored tactile frames) are taken as they are: nothing is cropped.
            crop="none (frames already 240x320)" if self._size == _TACTILE_WH else f"{self.crop} per side",
            rate_hz=self._rate,
            settings={"loop": self.loop, "frames": len(self._files) or None, "raw_mjpg": self._raw_packets},
            markers=self._tracker is not None,
        )

    # --- device -----------------------------------------------------------------------------------
    def _open(self) -> None:
        if not self.path.exists():
            raise DeviceNotFound(f"video:{self.path}: no such file or folder")
        if self.path.is_dir():
            self._files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise DeviceNotFound(
                    f"video:{self.path}: the folder has no images ({', '.join(IMAGE_SUFFIXES)})"
                )
            self._size = self._size or _image_size(self._files[0])
        else:
            self._open_video()
        self._pos = 0
        self.finished = False
        self._next_time = max(self._next_time, time.time())  # a loop's restart keeps the frame grid
        if self._tracker is not None:
            self._tracker.reset()

    def _open_video(self) -> None:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise DeviceNotFound(f"video:{self.path}: OpenCV cannot open this video")
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._size = self._size or ((width, height) if width > 0 and height > 0 else None)
        fps = cap.get(cv2.CAP_PROP_FPS)
        self._rate = self.rate_hz or (fps if fps and fps > 0 else NOMINAL_FPS)
        # Ask for the undecoded packets: MJPG packets then take the live sensor's reduced-size decode.
        self._raw_packets = bool(cap.set(cv2.CAP_PROP_FORMAT, -1))
        if self._raw_packets:
            ok, packet = cap.read()
            is_jpeg = (
                ok
                and packet is not None
                and packet.size > 2
                and packet.reshape(-1)[:2].tolist() == [255, 216]
            )
            cap.release()
            cap = cv2.VideoCapture(str(self.path))
            if is_jpeg:
                cap.set(cv2.CAP_PROP_FORMAT, -1)
            self._raw_packets = is_jpeg
        self._cap = cap

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _frame_image(self) -> np.ndarray | None:
        """The next 240x320 image, or ``None`` at the end of the replay."""
        if self._files:
            if self._pos >= len(self._files):
                return None
            path = self._files[self._pos]
            self._pos += 1
            data = np.fromfile(path, np.uint8)
            if path.suffix.lower() in _JPEG_SUFFIXES:
                return self._process_jpeg(data)
            image = cv2.imdecode(data, cv2.IMREAD_COLOR)
            if image is None:
                raise FrameDecodeError(f"{path} is not a readable image")
            return self._process_decoded(image)
        ok, frame = self._cap.read()
        if not ok or frame is None:
            return None
        self._pos += 1
        if self._raw_packets:
            return self._process_jpeg(frame.reshape(-1))
        return self._process_decoded(frame)

    def _process_jpeg(self, data: np.ndarray) -> np.ndarray:
        size = jpeg_size(data[:65536])
        self._size = self._size or size
        if size == _TACTILE_WH:  # a stored tactile frame: no crop, no resize
            image = cv2.imdecode(data, cv2.IMREAD_COLOR)
            if image is None:
                raise FrameDecodeError("JPEG did not decode")
            return image
        return decode_frame(data, self.crop, self.reduction)

    def _process_decoded(self, image: np.ndarray) -> np.ndarray:
        self._size = self._size or (image.shape[1], image.shape[0])
        if image.shape == TACTILE_SHAPE:
            return image
        return process_image(image, self.crop)

    def _grab(self) -> TactileFrame:
        while True:
            try:
                image = self._frame_image()
            except FrameDecodeError as exc:
                self.skipped += 1
                log.warning("video:%s: skipped frame %d: %s", self.path, self._pos, exc)
                continue
            if image is not None:
                break
            if not self.loop:
                self.finished = True
                log.info("video:%s: end of replay after %d frames", self.path, self._pos)
                self._stop.wait()  # nothing more to deliver; the capture thread ends on disconnect
                raise DeviceDisconnected(f"video:{self.path}: end of replay")
            self._close()
            self._open()
        # Pace the replay: release each frame at its time, as a camera would.
        wait = self._next_time - time.time()
        if wait > 0:
            self._stop.wait(wait)
        timestamp = time.time()
        self._next_time = max(self._next_time + 1.0 / self._rate, timestamp - 1.0 / self._rate)
        shear = self._tracker.update(image) if self._tracker is not None else None
        return TactileFrame(image, timestamp, 0, shear, None)


def open_spec(spec: str, **options: Any) -> VideoSensor:
    """The registry's factory for ``video:PATH`` (``options``: :class:`VideoSensor`'s)."""
    path = spec.partition(":")[2]
    if not path.strip():
        raise SensorSpecError("video: needs a path, e.g. video:/data/press.avi or video:/data/frames/")
    return VideoSensor(path, **options)
