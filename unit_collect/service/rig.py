"""The rig as the service owns it: one sensor, one mocap source and the one recorder.

Recording belongs to the server, not to a browser: every page sees (and may stop) the same recording,
a reload shows its state, and a browser that goes away changes nothing. The recorder is bound to one
dataset; selecting another dataset (while idle) replaces the recorder but keeps the devices connected.
Frame and mocap listeners registered here survive that replacement.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from unit_collect.recorder import EpisodeResult, LiveFrame, Recorder, RecorderConfig
from unit_collect.service import devices
from unit_collect.service.datasets import DatasetRegistry
from unit_collect.service.errors import Conflict, Unavailable
from unit_collect.service.models import EpisodeEnd, RecordingStart, RecordingStatus
from unit_collect.service.settings import ServiceSettings
from unit_collect.store import EpisodeMeta, StoreError

logger = logging.getLogger(__name__)

DEFAULT_DATASET = "default"


class Rig:
    """Devices and recorder of the service (thread-safe)."""

    def __init__(self, settings: ServiceSettings, datasets: DatasetRegistry) -> None:
        self.settings = settings
        self.datasets = datasets
        self.sensor: Any | None = None
        self.mocap: Any | None = None
        self.sensor_error: str | None = None
        self.mocap_error: str | None = None
        self.recorder: Recorder | None = None
        self.dataset: str | None = None
        self.object_name: str | None = None
        self.last_result: EpisodeResult | None = None
        self._lock = threading.RLock()
        self._frame_listeners: list[Callable[[LiveFrame], None]] = []
        self._remove_frame_listener: Callable[[], None] | None = None

    # --- life cycle -------------------------------------------------------------------------------------

    def open(self) -> None:
        """Connect the devices and bind the recorder to the most recent dataset (or ``default``)."""
        if self.settings.sensor == "none":
            self.sensor_error = "no sensor (started with --sensor none)"
        else:
            self.sensor, self.mocap, self.sensor_error, self.mocap_error = devices.open_devices(
                self.settings.sensor,
                self.settings.mocap,
                self.recorder_config(),
                sim_render_size=self.settings.sim_render_size,
            )
        if self.sensor is not None:
            name = self.datasets.most_recent() if self.datasets.names() else DEFAULT_DATASET
            try:
                self.select(name, self.object_name or devices.default_object(self.settings.sensor))
            except StoreError as exc:  # e.g. another process records into it: pick one on the page
                logger.warning("not recording into %r: %s", name, exc)

    def close(self) -> None:
        """Stop any episode (committed), close the recorder, disconnect the devices. Safe twice."""
        with self._lock:
            self._close_recorder()
            for device in (self.sensor, self.mocap):
                if device is not None:
                    try:
                        device.disconnect()
                    except Exception:
                        logger.exception("disconnecting %r failed", device)
            self.sensor = self.mocap = None

    def recorder_config(self) -> RecorderConfig:
        """Recording settings; with both simulators the object's rigid body is named after the object."""
        config = RecorderConfig(
            target_minutes=self.settings.target_minutes, rate_hz=self.settings.live_rate_hz
        )
        if devices.is_sim_pair(self.settings.sensor, self.settings.mocap):
            config = config.model_copy(update={"object_body": devices.default_object(self.settings.sensor)})
        return config

    # --- recording ------------------------------------------------------------------------------------------

    def select(self, dataset: str, object_name: str) -> None:
        """Record into ``dataset`` (created when missing), for ``object_name``; only while idle."""
        with self._lock:
            if self.sensor is None:
                raise Unavailable(f"cannot record: {self.sensor_error or 'no sensor'}")
            if self.recorder is not None and self.recorder.state != "idle":
                raise Conflict("a recording is running: stop it before switching dataset")
            self.object_name = object_name
            if dataset == self.dataset and self.recorder is not None:
                return
            store = self.datasets.get_or_create(dataset)
            self._close_recorder()
            recorder = Recorder(store, self.sensor, self.mocap, self.recorder_config())
            recorder.connect()
            self.recorder = recorder
            self.dataset = dataset
            self._remove_frame_listener = recorder.add_frame_listener(self._on_frame)
            logger.info("recording into dataset %r", dataset)

    def start(self, request: RecordingStart) -> RecordingStatus:
        """Start an episode (after the countdown); 409 when one is already running."""
        with self._lock:
            if request.dataset is not None or request.object is not None:
                self.select(
                    request.dataset or self.dataset or DEFAULT_DATASET,
                    request.object or self.object_name or "",
                )
            recorder = self._require_recorder()
            if recorder.state != "idle":
                raise Conflict(f"already {recorder.state}: one recording at a time across all browsers")
            if not self.object_name:
                raise Conflict("choose the object before recording")
            info = getattr(self.sensor, "info", None)
            meta = EpisodeMeta(
                object=self.object_name,
                operator=request.operator,
                notes=request.notes,
                tags=list(request.tags),
                sensor_serial=getattr(info, "serial", None),
                camera=dict(getattr(info, "settings", {}) or {}),
            )
            # The countdown is chosen per episode on the page; the recorder reads it when the episode starts.
            recorder.config = recorder.config.model_copy(update={"countdown_s": request.countdown_s})
            try:
                recorder.start_episode(meta, duration_s=request.duration_s)
            except RuntimeError as exc:
                raise Conflict(str(exc)) from exc
            self.last_result = None
        return self.status()

    def stop(self) -> RecordingStatus:
        """End the episode (committed) or cancel its countdown; nothing running is not an error."""
        with self._lock:
            recorder = self._require_recorder()
            if recorder.state != "idle":
                self.last_result = recorder.stop(reason="stopped from the dashboard")
        return self.status()

    def discard_last(self) -> RecordingStatus:
        """Discard the last committed episode of the selected dataset (undoable by undelete)."""
        with self._lock:
            recorder = self._require_recorder()
            try:
                recorder.discard_last()
            except RuntimeError as exc:
                raise Conflict(str(exc)) from exc
            self.last_result = None
        return self.status()

    def is_recording(self, dataset: str | None = None) -> bool:
        """Whether an episode (or its countdown) is in progress, into ``dataset`` when given."""
        recorder = self.recorder
        busy = recorder is not None and recorder.state != "idle"
        return busy and (dataset is None or dataset == self.dataset)

    def status(self) -> RecordingStatus:
        """Shared recording state (what every browser shows)."""
        recorder = self.recorder
        health = recorder.status() if recorder is not None else None
        result = self.last_result
        return RecordingStatus(
            dataset=self.dataset,
            object=self.object_name,
            health=health,
            line=health.line() if health is not None else (self.sensor_error or ""),
            last_result=EpisodeEnd(
                index=result.index,
                frames=result.frames,
                duration_s=result.duration_s,
                tags=list(result.tags),
                reason=result.reason,
            )
            if result is not None
            else None,
            sensor_error=self.sensor_error,
        )

    # --- listeners ----------------------------------------------------------------------------------------

    def add_frame_listener(self, fn: Callable[[LiveFrame], None]) -> Callable[[], None]:
        """``fn(LiveFrame)`` for every frame (on the recorder's listener thread); returns a remover."""
        with self._lock:
            self._frame_listeners.append(fn)

        def remove() -> None:
            with self._lock:
                if fn in self._frame_listeners:
                    self._frame_listeners.remove(fn)

        return remove

    def _on_frame(self, frame: LiveFrame) -> None:
        for fn in list(self._frame_listeners):
            try:
                fn(frame)
            except Exception:
                logger.exception("frame listener %r failed", fn)

    def _require_recorder(self) -> Recorder:
        if self.recorder is None:
            if self.sensor is not None:
                raise Conflict("choose a dataset and an object first (POST /api/recording/select)")
            raise Unavailable(f"cannot record: {self.sensor_error or 'no sensor connected'}")
        return self.recorder

    def _close_recorder(self) -> None:
        if self._remove_frame_listener is not None:
            self._remove_frame_listener()
            self._remove_frame_listener = None
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
