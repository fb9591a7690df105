"""The rig as the service owns it: one sensor, one mocap source and the one recorder.

Recording belongs to the server, not to a browser: every page sees (and may stop) the same recording,
a reload shows its state, and a browser that goes away changes nothing. The recorder is bound to one
dataset; selecting another dataset (while idle) replaces the recorder but keeps the devices connected.
Frame and mocap listeners registered here survive that replacement.

Discard last acts only on the episode this rig committed last into the selected dataset since that
dataset was selected, and only while it is still the dataset's last episode: it soft-deletes it (the
Episodes page shows it deleted, Undo restores it), so a press never removes data for good.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from unit_collect.app.recorder import (
    DeviceRig,
    LiveFrame,
    Recorder,
    RecorderConfig,
    check_store_layout,
    episode_meta,
    open_rig,
    rig_layout,
)
from unit_collect.app.service import devices
from unit_collect.app.service.datasets import ZARR_NAME, DatasetRegistry
from unit_collect.app.service.errors import Conflict, Unavailable
from unit_collect.app.service.models import EpisodeEnd, RecordingStart, RecordingStatus
from unit_collect.app.service.settings import ServiceSettings
from unit_collect.core.store import EpisodeStore, StoreError

logger = logging.getLogger(__name__)

DEFAULT_DATASET = "default"


class Rig:
    """Devices and recorder of the service (thread-safe)."""

    def __init__(self, settings: ServiceSettings, datasets: DatasetRegistry) -> None:
        self.settings = settings
        self.datasets = datasets
        self.devices: DeviceRig | None = None
        self.sensor: Any | None = None
        self.mocap: Any | None = None
        self.sensor_error: str | None = None
        self.mocap_error: str | None = None
        self.recorder: Recorder | None = None
        self.dataset: str | None = None
        self.object_name: str | None = None
        self.problem: str | None = None  # why the selected dataset cannot take this rig's episodes
        self._lock = threading.RLock()
        self._frame_listeners: list[Callable[[LiveFrame], None]] = []
        self._remove_frame_listener: Callable[[], None] | None = None

    # --- life cycle -------------------------------------------------------------------------------------

    def open(self) -> None:
        """Connect the devices and bind the recorder to the most recent dataset (or ``default``)."""
        if self.settings.sensor == "none":
            self.sensor_error = "no sensor (started with --sensor none)"
        else:  # the same rig spec and open_rig as `unit-collect record`; a failed device is reported
            rig = open_rig(devices.rig_spec(self.settings), keep_going=True).connect(keep_going=True)
            self.devices = rig
            self.sensor, self.mocap = rig.sensor, rig.mocap
            self.sensor_error, self.mocap_error = rig.sensor_error, rig.mocap_error
        if self.sensor is not None:
            name = self._first_fitting_dataset()
            try:
                self.select(
                    name,
                    self.object_name or devices.default_object(self.settings.sensor),
                    create=name == DEFAULT_DATASET,
                )
            except StoreError as exc:  # e.g. another process records into it: pick one on the page
                logger.warning("not recording into %r: %s", name, exc)

    def close(self) -> None:
        """Stop any episode (committed), close the recorder, disconnect the devices. Safe twice."""
        with self._lock:
            self._close_recorder()
            if self.devices is not None:
                self.devices.disconnect()
            self.sensor = self.mocap = self.devices = None

    def _first_fitting_dataset(self) -> str:
        """The most recently modified dataset this rig can record into; else the most recent one (the
        page then says why it cannot record into it: no dataset is created behind the user's back);
        ``default`` when there is none."""
        by_age = self.datasets.by_age()
        for name in reversed(by_age):
            if self._fit_problem(name) is None:
                return name
        return by_age[-1] if by_age else DEFAULT_DATASET

    def _fit_problem(self, name: str, store: EpisodeStore | None = None) -> str | None:
        """Why an episode of this rig could not go into dataset ``name`` (other frame keys, raw mocap
        fields or pose frame: what the recorder would refuse at Record), or None."""
        if self.sensor is None:
            return None
        layout = rig_layout(self.sensor.info, self.recorder_config(), with_mocap=self.mocap is not None)
        try:
            if store is None:
                if not (self.datasets.path(name) / ZARR_NAME).is_dir():
                    return None
                store = EpisodeStore.open(self.datasets.path(name), mode="r")
            check_store_layout(store, layout)
        except StoreError as exc:  # other frame keys (FrameError), or a store that does not open
            return f"cannot record into {name!r}: {exc}"
        return None

    def recorder_config(self) -> RecorderConfig:
        """Recording settings, with the rig spec's rigid body names (as `unit-collect record`'s)."""
        return devices.rig_spec(self.settings).recorder_config(
            target_minutes=self.settings.target_minutes, rate_hz=self.settings.live_rate_hz
        )

    # --- recording ------------------------------------------------------------------------------------------

    def select(self, dataset: str, object_name: str, *, create: bool = False) -> None:
        """Record into ``dataset``, for ``object_name``; only while idle.

        An unknown dataset is a 404, never created here (a typo must not make a store): creating is its
        own action (``POST /api/datasets``). Only the server's start-up choice passes ``create``.
        """
        with self._lock:
            if self.sensor is None:
                raise Unavailable(f"cannot record: {self.sensor_error or 'no sensor'}")
            if self.recorder is not None and self.recorder.state != "idle":
                raise Conflict("a recording is running: stop it before switching dataset")
            self.object_name = object_name
            if dataset == self.dataset and self.recorder is not None:
                return
            if create:
                store = self.datasets.get_or_create(dataset)
            else:
                store = self.datasets.get(dataset, missing="create it first (New… on the Collect page)")
            self._close_recorder()
            recorder = Recorder(store, self.sensor, self.mocap, self.recorder_config())
            recorder.connect()
            self.recorder = recorder
            self.dataset = dataset
            self._remove_frame_listener = recorder.add_frame_listener(self._on_frame)
            self.problem = self._fit_problem(dataset, store)
            if self.problem:
                logger.warning("%s", self.problem)
            logger.info("recording into dataset %r", dataset)

    def start(self, request: RecordingStart) -> RecordingStatus:
        """Start an episode (after the countdown); 409 when one is already running."""
        with self._lock:
            busy = self.recorder is not None and self.recorder.state != "idle"
            if busy:  # before any switch of dataset: the answer is about the recording, not the dataset
                raise Conflict(f"already {self.recorder.state}: one recording at a time across all browsers")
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
            # The countdown is chosen per episode on the page; the recorder reads it when the episode starts.
            recorder.config = recorder.config.model_copy(update={"countdown_s": request.countdown_s})
            meta = episode_meta(  # the provenance `unit-collect record` keeps, field for field
                self.devices,  # type: ignore[arg-type]  (set whenever there is a recorder)
                recorder.config,
                object_name=self.object_name,
                operator=request.operator,
                session=request.session,
                notes=request.notes,
                tags=list(request.tags),
            )
            if self.problem:
                raise Conflict(f"{self.problem}; choose another dataset, or make a new one")
            try:
                recorder.start_episode(meta, duration_s=request.duration_s)
            except RuntimeError as exc:
                raise Conflict(str(exc)) from exc
        return self.status()

    def stop(self) -> RecordingStatus:
        """End the episode (committed) or cancel its countdown; nothing running is not an error."""
        with self._lock:
            recorder = self._require_recorder()
            if recorder.state != "idle":
                recorder.stop(reason="stopped from the dashboard")
        return self.status()

    def discard_last(self) -> RecordingStatus:
        """Soft-delete the episode this rig recorded last into the selected dataset (undo: undelete).

        409 while recording, when nothing was recorded into the dataset since it was selected, and when
        that episode is no longer the dataset's last one or is deleted already. The answer's
        ``discarded`` names the episode, for the page's Undo.
        """
        with self._lock:
            recorder = self._require_recorder()
            if recorder.state != "idle":
                raise Conflict("an episode is being recorded: press Stop before discarding")
            target = self._discard_target(recorder)
            if isinstance(target, str):
                raise Conflict(target)
            index, uuid = target
            dataset = self.dataset or DEFAULT_DATASET
            with self.datasets.edit(dataset, recording=False) as store:
                store.delete(uuid)
            recorder.refresh_minutes()
            logger.info("discarded (soft-deleted) episode %d (%s) of %r", index, uuid, dataset)
            status = self.status()
            status.discarded = self.datasets.episode(dataset, index)
        return status

    def _discard_target(self, recorder: Recorder) -> tuple[int, str] | str:
        """``(index, uuid)`` of the episode Discard last would delete, or why there is none."""
        last = recorder.last_committed
        if last is None or last.index is None or last.uuid is None:
            return (
                f"nothing was recorded into {self.dataset!r} since it was selected: only the episode "
                "recorded here last can be discarded; delete others on the Episodes page"
            )
        store = recorder.store
        n = store.n_episodes
        latest = store.episode_meta(n - 1) if n else None
        if latest is None or latest.uuid != last.uuid:
            return (
                f"episode {last.index} recorded here is no longer the last one of {self.dataset!r}: "
                "delete episodes on the Episodes page"
            )
        if latest.deleted:
            return f"episode {last.index} is discarded already: undo it on the Episodes page"
        return last.index, last.uuid

    def release_dataset(self, dataset: str) -> None:
        """Stop recording into ``dataset`` (it is being deleted): 409 while an episode records into it;
        otherwise the recorder bound to it is closed and nothing is selected until the page picks one."""
        with self._lock:
            if dataset != self.dataset:
                return
            if self.is_recording():
                raise Conflict(f"an episode is being recorded into {dataset!r}: stop it before deleting")
            self._close_recorder()
            self.dataset = None
            self.problem = None

    def dataset_edited(self, dataset: str) -> None:
        """Episodes of ``dataset`` were edited on the pages (deleted, restored, relabelled): recount the
        minutes recorded toward the target when it is the selected dataset."""
        recorder = self.recorder
        if recorder is not None and dataset == self.dataset:
            recorder.refresh_minutes()

    def is_recording(self, dataset: str | None = None) -> bool:
        """Whether an episode (or its countdown) is in progress, into ``dataset`` when given."""
        recorder = self.recorder
        busy = recorder is not None and recorder.state != "idle"
        return busy and (dataset is None or dataset == self.dataset)

    def status(self) -> RecordingStatus:
        """Shared recording state (what every browser shows)."""
        recorder = self.recorder
        health = recorder.status() if recorder is not None else None
        # The last episode that ended, however it ended (Stop, its duration, the sensor going away).
        result = recorder.last_result if recorder is not None else None
        target = self._discard_target(recorder) if recorder is not None else None
        return RecordingStatus(
            dataset=self.dataset,
            object=self.object_name,
            health=health,
            line=health.line() if health is not None else (self.sensor_error or ""),
            last_result=EpisodeEnd(
                index=result.index,
                uuid=result.uuid,
                frames=result.frames,
                duration_s=result.duration_s,
                tags=list(result.tags),
                reason=result.reason,
                frames_lost=result.frames_lost,
            )
            if result is not None
            else None,
            sensor_error=self.sensor_error,
            problem=self.problem,
            discardable=target[0] if isinstance(target, tuple) else None,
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
