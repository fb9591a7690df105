"""The live view's fan-out: one JPEG per frame, sent to every WebSocket viewer, latest-only per viewer.

Wire format of ``WS /ws/live`` (server to browser):

- **binary** message per tactile frame: ``uint32`` little-endian length ``n``, then ``n`` bytes of UTF-8
  JSON header, then the JPEG (BGR frames encoded as a normal colour JPEG). Header keys: ``t`` (capture
  time, host epoch s), ``index``, ``t_sent`` (host epoch s when it was queued), ``pose`` (7 floats,
  ``T_sensor_object``, metres + xyzw, or null), ``pose_valid``, ``true_pose``, ``recording``,
  ``episode_frame``.
- **text** message about twice a second: ``{"type": "status", "recording": RecordingStatus}``.

Frames come straight from the sensor: a reader thread takes each new frame with ``sensor.read()`` (its
own cursor; the recorder samples with ``read_latest`` on its tick and is not affected), so the live view
does not wait for the recorder's next tick. The pose fields come from the recorder's latest aligned
frame (at most one tick older than the image). Each frame is encoded once, only while someone watches,
at most ``rate_hz`` times a second. Each viewer has a one-slot mailbox: a slow browser skips frames
instead of queueing them, so it can neither delay other viewers nor the recording.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from hardware.errors import HardwareError
from unit_collect.app.recorder import LiveFrame
from unit_collect.app.service.rig import Rig

logger = logging.getLogger(__name__)

STATUS_PERIOD_S = 0.5


def _floats(value: np.ndarray | None) -> list[float] | None:
    if value is None:
        return None
    flat = np.asarray(value, dtype=np.float64).ravel()
    return [float(v) if np.isfinite(v) else None for v in flat]  # type: ignore[misc]  # JSON has no NaN


def pack_frame(header: dict, jpeg: bytes) -> bytes:
    """The binary live message: length-prefixed JSON header followed by the JPEG bytes."""
    head = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack("<I", len(head)) + head + jpeg


def unpack_frame(message: bytes) -> tuple[dict, bytes]:
    """Inverse of :func:`pack_frame` (used by the tests and the benchmark)."""
    (n,) = struct.unpack_from("<I", message)
    return json.loads(message[4 : 4 + n]), message[4 + n :]


class Viewer:
    """One WebSocket viewer's mailbox: the newest frame and the newest status, nothing older."""

    def __init__(self) -> None:
        self.frame: bytes | None = None
        self.status: str | None = None
        self.skipped = 0
        self.sent = 0
        self._event = asyncio.Event()

    def offer_frame(self, message: bytes) -> None:
        if self.frame is not None:
            self.skipped += 1
        self.frame = message
        self._event.set()

    def offer_status(self, text: str) -> None:
        self.status = text
        self._event.set()

    async def next(self) -> list[bytes | str]:
        """Wait for something new; the frame comes before the status."""
        await self._event.wait()
        self._event.clear()
        out: list[bytes | str] = [m for m in (self.frame, self.status) if m is not None]
        self.frame = self.status = None
        return out


class LiveHub:
    """Receives frames from the rig, encodes them at ``rate_hz`` and fans them out to viewers."""

    def __init__(self, rig: Rig, *, rate_hz: float = 10.0, jpeg_quality: int = 80) -> None:
        self.rig = rig
        self.min_period_s = 1.0 / rate_hz
        self.jpeg_quality = jpeg_quality
        self.viewers: set[Viewer] = set()
        self.frames_encoded = 0
        self._last_t = 0.0
        self._last_live: LiveFrame | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._remove: Callable[[], None] | None = None
        self._status_task: asyncio.Task | None = None
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._remove = self.rig.add_frame_listener(self._on_live_frame)
        self._status_task = asyncio.create_task(self._status_loop(), name="live-status")
        self.sensor_ready()

    def sensor_ready(self) -> None:
        """Start reading the sensor once the rig has one (the devices come up after the server starts)."""
        if self.rig.sensor is not None and self._reader is None and self._loop is not None:
            self._stop.clear()
            self._reader = threading.Thread(target=self._read_loop, name="live-reader", daemon=True)
            self._reader.start()

    async def stop(self) -> None:
        self._stop.set()
        if self._reader is not None:
            await asyncio.to_thread(self._reader.join, 5.0)
            self._reader = None
        if self._remove is not None:
            self._remove()
            self._remove = None
        if self._status_task is not None:
            self._status_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._status_task
            self._status_task = None

    def subscribe(self) -> Viewer:
        viewer = Viewer()
        self.viewers.add(viewer)
        viewer.offer_status(self._status_text())
        return viewer

    def unsubscribe(self, viewer: Viewer) -> None:
        self.viewers.discard(viewer)

    def _on_live_frame(self, frame: LiveFrame) -> None:
        """Recorder listener thread: keep the newest aligned pose for the frame headers."""
        self._last_live = frame

    def _read_loop(self) -> None:
        """Take every new sensor frame as it arrives; encode and hand over the due ones."""
        sensor = self.rig.sensor
        while not self._stop.is_set() and sensor is not None:
            try:
                frame = sensor.read(timeout_ms=500)
            except HardwareError as exc:  # time-out or a disconnected sensor: the health line says why
                logger.debug("live view: %s", exc)
                self._stop.wait(0.2)
                continue
            if self.viewers and frame.timestamp - self._last_t >= 0.9 * self.min_period_s:
                self._last_t = frame.timestamp
                self._encode(frame)

    def _encode(self, frame: Any) -> None:
        ok, jpeg = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok or self._loop is None:
            logger.warning("JPEG encoding of frame %d failed", frame.index)
            return
        live = self._last_live
        header = {
            "t": float(frame.timestamp),
            "index": int(frame.index),
            "t_sent": time.time(),
            "pose": _floats(live.pose) if live is not None else None,
            "pose_valid": bool(live.pose_valid) if live is not None else False,
            "true_pose": _floats(frame.true_pose),
            "recording": self.rig.is_recording(),
            "episode_frame": live.episode_frame if live is not None and live.recording else None,
        }
        message = pack_frame(header, jpeg.tobytes())
        self.frames_encoded += 1
        with contextlib.suppress(RuntimeError):  # the loop closed during shutdown
            self._loop.call_soon_threadsafe(self._publish, message)

    def _publish(self, message: bytes) -> None:
        for viewer in list(self.viewers):
            viewer.offer_frame(message)

    def _status_text(self) -> str:
        status = self.rig.status()
        return json.dumps({"type": "status", "recording": status.model_dump(mode="json")})

    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(STATUS_PERIOD_S)
            if not self.viewers:
                continue
            try:
                text = await asyncio.to_thread(self._status_text)
            except Exception:
                logger.exception("building the live status failed")
                continue
            for viewer in list(self.viewers):
                viewer.offer_status(text)
