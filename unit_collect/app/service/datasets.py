"""The datasets of the data directory, each an :class:`~unit_collect.core.store.EpisodeStore`.

The service opens a dataset for writing once (``mode="a"`` takes the store's one-writer lock) and shares
that store between the recorder and every edit the pages make, so there is one writer per dataset.
Edits go through :meth:`DatasetRegistry.edit`, which serialises them per dataset.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
from pydantic import ValidationError

from unit_collect.app.recorder import (
    TAG_CLOCK_JUMP,
    TAG_MOCAP_RESTARTED,
    TAG_MOCAP_SILENT,
    TAG_SENSOR_DISCONNECTED,
)
from unit_collect.app.service.errors import Conflict, Invalid, NotFound, invalid_fields
from unit_collect.app.service.models import DatasetInfo, EpisodeInfo, EpisodeSeries, ObjectMinutes
from unit_collect.app.service.paths import safe_child
from unit_collect.core.conventions import (
    POSE6D_KEY,
    POSE_VALID_KEY,
    TACTILE_KEY,
    TIMESTAMP_KEY,
    TRUE_POSE6D_KEY,
)
from unit_collect.core.splits import SPLIT_ATTR
from unit_collect.core.store import EpisodeMeta, EpisodeStore, StoreExistsError

logger = logging.getLogger(__name__)

ZARR_NAME = "replay_buffer.zarr"


class DatasetRegistry:
    """Datasets under ``root`` (``root/NAME/replay_buffer.zarr``), opened lazily, one writer each."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._stores: dict[str, EpisodeStore] = {}
        self._locks: dict[str, threading.RLock] = {}
        self._guard = threading.Lock()

    def names(self) -> list[str]:
        """Dataset names, sorted."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name for p in self.root.iterdir() if (p / ZARR_NAME).is_dir() and not p.name.startswith(".")
        )

    def by_age(self) -> list[str]:
        """Dataset names, the one modified last at the end."""
        return sorted(self.names(), key=lambda n: (self.root / n / ZARR_NAME / ".zattrs").stat().st_mtime)

    def path(self, name: str) -> Path:
        """Directory of dataset ``name`` (refuses names that would leave the data directory)."""
        return safe_child(self.root, name)

    def existing_path(self, name: str, missing: str = "") -> Path:
        """Directory of dataset ``name``; 404 when there is none (``missing``: what to do then)."""
        path = self.path(name)
        if not (path / ZARR_NAME).is_dir():
            raise NotFound(f"no dataset {name!r} in {self.root}" + (f": {missing}" if missing else ""))
        return path

    def get(self, name: str, missing: str = "") -> EpisodeStore:
        """The dataset's store, opened for writing on first use (404 naming ``missing`` when none)."""
        with self._guard:
            store = self._stores.get(name)
            if store is None:
                store = EpisodeStore.open(self.existing_path(name, missing), mode="a")
                self._stores[name] = store
            return store

    def create(self, name: str) -> EpisodeStore:
        """A new empty dataset (409 when it exists)."""
        path = self.path(name)
        with self._guard:
            try:
                store = EpisodeStore.create(path)
            except StoreExistsError as exc:  # the store's message speaks Python (mode="a", exist_ok)
                raise Conflict(
                    f"a dataset named {name!r} already exists: "
                    "pick it in the Dataset list or choose another name"
                ) from exc
            self._stores[name] = store
        logger.info("created dataset %s", path)
        return store

    def get_or_create(self, name: str) -> EpisodeStore:
        if (self.path(name) / ZARR_NAME).is_dir():
            return self.get(name)
        return self.create(name)

    @contextmanager
    def edit(self, name: str, *, recording: bool) -> Iterator[EpisodeStore]:
        """The store with this dataset's edit lock held; refused while ``recording`` into it.

        Edits never race the recorder's commit that way. A ``ValueError`` from the store (trim past the
        end, a bad label value) becomes a 422 :class:`Invalid` (with the per-field ``errors`` of a
        pydantic error, never its raw dump).
        """
        if recording:
            raise Conflict(f"an episode is being recorded into {name!r}: stop it before editing")
        store = self.get(name)
        with self._guard:
            lock = self._locks.setdefault(name, threading.RLock())
        with lock:
            try:
                yield store
            except ValidationError as exc:
                raise invalid_fields(exc) from exc
            except ValueError as exc:
                raise Invalid(str(exc)) from exc

    def release(self, name: str) -> None:
        """Close dataset ``name``'s store (its writer lock goes), e.g. before it is moved to the trash."""
        with self._guard:
            store = self._stores.pop(name, None)
            self._locks.pop(name, None)
        if store is not None:
            store.close()

    def close(self) -> None:
        """Release every store's writer lock. Safe twice."""
        with self._guard:
            for store in self._stores.values():
                try:
                    store.close()
                except Exception:
                    logger.exception("closing %s failed", store)
            self._stores.clear()

    # --- views for the pages --------------------------------------------------------------------------------

    def info(self, name: str, *, target_minutes: float, recording: bool) -> DatasetInfo:
        store = self.get(name)
        metas = store.episode_metas()
        live = [m for m in metas if not m.deleted]
        by_object: dict[str | None, list[EpisodeMeta]] = {}
        for m in live:
            by_object.setdefault(m.object, []).append(m)
        objects = [
            ObjectMinutes(
                object=obj, episodes=len(ms), minutes=sum(kept_duration(m) or 0.0 for m in ms) / 60.0
            )
            for obj, ms in sorted(by_object.items(), key=lambda kv: str(kv[0]))
        ]
        return DatasetInfo(
            name=name,
            episodes=len(live),
            deleted=len(metas) - len(live),
            frames=sum(_kept_frames(m) for m in live),
            minutes=sum(o.minutes for o in objects),
            objects=objects,
            target_minutes=target_minutes,
            recording=recording,
            frozen_split=(store.get_attr(SPLIT_ATTR, None) or {}).get("digest"),
        )

    def episodes(self, name: str) -> list[EpisodeInfo]:
        store = self.get(name)
        has_pose = POSE6D_KEY in store.keys
        valid = store.read_range(POSE_VALID_KEY, 0, store.n_frames) if POSE_VALID_KEY in store.keys else None
        return [
            episode_info(i, m, has_pose, _valid_fraction(valid, store.episode_range(i), m))
            for i, m in enumerate(store.episode_metas())
        ]

    def episode(self, name: str, index: int) -> EpisodeInfo:
        store = self.get(name)
        meta = store.episode_meta(index)
        full = store.episode_range(index)
        valid = (
            store.read_range(POSE_VALID_KEY, full.start, full.stop) if POSE_VALID_KEY in store.keys else None
        )
        fraction = _valid_fraction(valid, slice(0, full.stop - full.start), meta)
        return episode_info(index, meta, POSE6D_KEY in store.keys, fraction)

    def frame_jpeg(
        self, name: str, index: int, frame: int, *, quality: int = 85, max_width: int = 320
    ) -> bytes:
        """Stored frame ``frame`` (untrimmed numbering) of an episode as JPEG bytes."""
        store = self.get(name)
        full = store.episode_range(index)
        n = full.stop - full.start
        if not 0 <= frame < n:
            raise NotFound(f"episode {index} of {name!r} has frames 0..{n - 1}, not {frame}")
        if TACTILE_KEY not in store.keys:
            raise NotFound(f"dataset {name!r} stores no {TACTILE_KEY}")
        image = store.read_frames(TACTILE_KEY, [full.start + frame])[0]
        if image.shape[1] > max_width:
            scale = max_width / image.shape[1]
            image = cv2.resize(
                image, (max_width, round(image.shape[0] * scale)), interpolation=cv2.INTER_AREA
            )
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise NotFound(f"frame {frame} of episode {index} could not be encoded")
        return jpeg.tobytes()

    def series(self, name: str, index: int) -> EpisodeSeries:
        """Timestamps and poses of every stored frame (the player shows the trim on top)."""
        store = self.get(name)
        data = episode_arrays(store, index)
        ts, pose, valid, true = (data[k] for k in ("timestamp", "pose", "pose_valid", "true_pose"))
        full = store.episode_range(index)
        return EpisodeSeries(
            timestamp=_jsonable(ts) if ts is not None else [float(i) for i in range(full.stop - full.start)],
            pose=_jsonable(pose) if pose is not None else None,
            pose_valid=[bool(v) for v in valid] if valid is not None else None,
            true_pose=_jsonable(true) if true is not None else None,
        )


def episode_arrays(store: EpisodeStore, index: int) -> dict[str, np.ndarray | None]:
    """``timestamp``, ``pose``, ``pose_valid`` and ``true_pose`` of every stored frame of an episode (None
    where the dataset has no such key): what the player and the exports show."""
    full = store.episode_range(index)
    keys = {
        "timestamp": TIMESTAMP_KEY,
        "pose": POSE6D_KEY,
        "pose_valid": POSE_VALID_KEY,
        "true_pose": TRUE_POSE6D_KEY,
    }
    return {
        name: store.read_range(key, full.start, full.stop) if key in store.keys else None
        for name, key in keys.items()
    }


class DataDirError(ValueError):
    """``--data`` names a datasets folder (or a dataset) instead of the data directory."""


def check_data_dir(data_dir: Path, datasets_dir: Path) -> None:
    """Refuse a data directory that holds stores itself and has no ``datasets/`` yet, before anything
    is created in it: serving it would make ``datasets/``, ``runs/`` and the job queue inside the user's
    datasets folder (or inside a dataset), and list none of the datasets that are there."""
    if datasets_dir.is_dir() or not data_dir.is_dir():
        return
    if (data_dir / ZARR_NAME).is_dir():
        raise DataDirError(
            f"{data_dir} is a dataset, not a data directory: use --data {data_dir.parent.parent} when it "
            f"lies in {data_dir.parent.parent}/datasets/, or move it into DIR/datasets/{data_dir.name}"
        )
    stores = sorted(
        p.name for p in data_dir.iterdir() if (p / ZARR_NAME).is_dir() and not p.name.startswith(".")
    )
    if not stores:
        return
    shown = ", ".join(stores[:5]) + (", ..." if len(stores) > 5 else "")
    if data_dir.name == datasets_dir.name:
        fix = f"use --data {data_dir.parent}"
    else:
        fix = f"move them into {datasets_dir}/ (mkdir {datasets_dir} && mv {data_dir}/NAME {datasets_dir}/)"
    raise DataDirError(
        f"{data_dir} holds datasets directly ({shown}): --data is the directory that contains "
        f"{datasets_dir.name}/, so {fix}"
    )


def layout_hints(data_dir: Path, datasets_dir: Path) -> list[str]:
    """Warnings about stores the service will not list: ``DIR/replay_buffer.zarr`` or
    ``DIR/NAME/replay_buffer.zarr`` outside ``datasets_dir`` (a new user's most likely mistake).

    Only the documented layout ``DIR/datasets/NAME`` is served, so a ``runs/`` or any other folder that
    happens to hold a store never turns into a dataset by accident; these hints say where to move it.
    """
    hints = []
    if (data_dir / ZARR_NAME).is_dir():
        hints.append(
            f"{data_dir} is itself a dataset, but --data is the data directory: datasets must live in "
            f"{datasets_dir}/NAME/{ZARR_NAME} (serve a directory whose datasets/ holds this one)"
        )
    try:
        children = sorted(p for p in data_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    except OSError:
        children = []
    for child in children:
        if (child / ZARR_NAME).is_dir() and child.resolve() != datasets_dir.resolve():
            hints.append(
                f"{child} looks like a dataset but is not listed: datasets must live in "
                f"{datasets_dir}/NAME/{ZARR_NAME} (move it: mv {child} {datasets_dir / child.name})"
            )
    return hints


def _kept_frames(meta: EpisodeMeta) -> int:
    if meta.trim is not None:
        return meta.trim[1] - meta.trim[0]
    return meta.n_frames or 0


def kept_duration(meta: EpisodeMeta) -> float | None:
    """Seconds of the frames kept by the trim: the stored duration scaled by the kept frame intervals
    (frames are evenly spaced at the recording rate, so this matches the timestamps to a tick)."""
    if meta.duration_s is None or meta.trim is None or not meta.n_frames or meta.n_frames < 2:
        return meta.duration_s
    return meta.duration_s * (_kept_frames(meta) - 1) / (meta.n_frames - 1)


#: Where an episode's metadata keeps whether it was reviewed (the store's status has valid/rejected only).
REVIEWED_EXTRA = "reviewed"
#: Tags the recorder sets itself: facts about the recording, kept when a user edits the tags.
QUALITY_TAGS = frozenset({TAG_SENSOR_DISCONNECTED, TAG_CLOCK_JUMP, TAG_MOCAP_SILENT, TAG_MOCAP_RESTARTED})


def review_of(meta: EpisodeMeta) -> str:
    """unreviewed, accepted or rejected (rejected is the store's status; accepted is a reviewed valid one)."""
    if meta.status == "rejected":
        return "rejected"
    return "accepted" if meta.extra.get(REVIEWED_EXTRA) else "unreviewed"


def review_fields(meta: EpisodeMeta, review: str) -> dict[str, object]:
    """The store fields that set ``review``: its status, and the reviewed flag in ``extra``."""
    extra = {**meta.extra, REVIEWED_EXTRA: review != "unreviewed"}
    return {"status": "rejected" if review == "rejected" else "valid", "extra": extra}


def frames_lost(meta: EpisodeMeta) -> dict[str, int]:
    """Frames lost while recording, by cause, as the recorder's metadata says (``extra["recording"]``):
    its ``frames_lost`` mapping when it has one, else the dropped-frame and late-tick counters."""
    stats = meta.extra.get("recording") or {}
    lost = stats.get("frames_lost")
    if isinstance(lost, dict):
        return {str(k): int(v) for k, v in lost.items() if isinstance(v, int | float)}
    counters = {"dropped": stats.get("dropped_frames"), "late": stats.get("late_ticks")}
    return {k: int(v) for k, v in counters.items() if isinstance(v, int | float)}


def _valid_fraction(valid: np.ndarray | None, full: slice, meta: EpisodeMeta) -> float | None:
    """Fraction of the kept frames whose pose is valid; ``full`` is the episode's range within ``valid``."""
    if valid is None:
        return None
    start, stop = meta.trim or (0, full.stop - full.start)
    kept = valid[full.start + start : full.start + stop]
    return float(np.mean(kept)) if len(kept) else None


def episode_info(
    index: int, meta: EpisodeMeta, has_pose: bool, valid_fraction: float | None = None
) -> EpisodeInfo:
    return EpisodeInfo(
        index=index,
        uuid=meta.uuid,
        object=meta.object,
        duration_s=kept_duration(meta),
        stored_duration_s=meta.duration_s,
        n_frames=_kept_frames(meta),
        stored_frames=meta.n_frames,
        status=meta.status,
        deleted=meta.deleted,
        tags=list(meta.tags),
        notes=meta.notes,
        class_label=meta.class_label,
        trim=meta.trim,
        invalid_spans=list(meta.invalid_spans),
        created=meta.created.isoformat(),
        recovered=meta.recovered,
        has_pose=has_pose,
        review=review_of(meta),
        rate_hz=meta.rate_hz,
        pose_valid_fraction=valid_fraction,
        frames_lost=frames_lost(meta),
        quality_tags=[t for t in meta.tags if t in QUALITY_TAGS],
    )


def _jsonable(array: np.ndarray) -> list:
    """Rows as lists with NaN/inf as None (JSON has no NaN)."""
    data = np.asarray(array, dtype=np.float64)
    out = data.astype(object)
    out[~np.isfinite(data)] = None
    return out.tolist()
