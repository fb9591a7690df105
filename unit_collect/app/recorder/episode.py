"""The episode being recorded: the store's live writer behind a disk thread, and what the health line
and the final metadata need (counters, tags, notes, frames lost by cause)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hardware.mocap import MocapFrame
from hardware.sensor import TactileFrame
from unit_collect.app.recorder.config import FrameLosses
from unit_collect.app.recorder.threads import DiskWriter
from unit_collect.core.conventions import (
    MARKER_GRID,
    POSE3D_KEY,
    POSE6D_KEY,
    POSE_VALID_KEY,
    SHEAR_KEY,
    TACTILE_KEY,
    TIMESTAMP_KEY,
    TRUE_POSE6D_KEY,
)
from unit_collect.core.store import EpisodeStore, EpisodeWriter


@dataclass
class LiveEpisode:
    """One episode from its first tick to its commit (used by the tick thread only)."""

    writer: EpisodeWriter
    duration_s: float | None
    t_start: float  # monotonic
    mocap_restarts0: int  # the mocap monitor's restart count when the episode began
    disk: DiskWriter = field(init=False)
    mocap_restarts: int = 0
    ticks: int = 0
    frames: int = 0
    valid: int = 0
    lost_sensor: int = 0
    lost_recorder: int = 0
    late: int = 0
    tags: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    keys: frozenset[str] | None = None
    first_t: float | None = None
    last_t: float | None = None

    def __post_init__(self) -> None:
        self.disk = DiskWriter(self.writer)

    def mark(self, tag: str, note: str) -> None:
        """Tag the episode (once per tag) and keep ``note`` for its notes."""
        if tag not in self.tags:
            self.tags.append(tag)
        self.notes.append(note)

    def losses(self) -> FrameLosses:
        """Frames lost so far, by cause."""
        return FrameLosses(sensor=self.lost_sensor, recorder=self.lost_recorder, disk=self.disk.rejected)

    @property
    def duration(self) -> float:
        """Capture time from the first frame to the last (s)."""
        return (self.last_t - self.first_t) if self.first_t is not None and self.last_t is not None else 0.0

    def write(self, frame: TactileFrame, pose: np.ndarray | None, valid: bool) -> None:
        """Queue one frame with its aligned pose (``None`` without mocap) for the store."""
        row: dict[str, Any] = {TACTILE_KEY: frame.image, TIMESTAMP_KEY: np.float64(frame.timestamp)}
        if pose is not None:
            row[POSE6D_KEY] = pose.astype(np.float32)
            row[POSE3D_KEY] = pose[3:].astype(np.float32)
            row[POSE_VALID_KEY] = np.bool_(valid)
        if frame.shear is not None:
            row[SHEAR_KEY] = np.asarray(frame.shear, dtype=np.float32)
        if frame.true_pose is not None:
            row[TRUE_POSE6D_KEY] = np.asarray(frame.true_pose, dtype=np.float32)
        if self.keys is None:
            self.keys = frozenset(row)
        elif SHEAR_KEY in self.keys and SHEAR_KEY not in row:
            # Marker tracking lost for a frame: keep the episode's columns (the store needs one key set).
            row[SHEAR_KEY] = np.full((*MARKER_GRID, 2), np.nan, np.float32)
        self.disk.append(row)
        self.frames += 1
        self.valid += int(valid)
        t = float(frame.timestamp)
        self.first_t = t if self.first_t is None else self.first_t
        self.last_t = t

    def write_raw(self, stream: str, frames: list[MocapFrame], bodies: tuple[str, ...]) -> None:
        """Queue mocap ``frames`` for raw ``stream``: times, frame number, each body's pose and valid bit."""
        for frame in frames:
            sample: dict[str, Any] = {
                TIMESTAMP_KEY: np.float64(frame.t_exposure),
                "t_received": np.float64(frame.t_received),
                "frame_number": np.int64(frame.frame_number),
            }
            for body in bodies:
                s = frame.bodies.get(body)
                sample[f"{body}_pose"] = np.asarray(
                    s.pose if s is not None else np.full(7, np.nan), np.float32
                )
                sample[f"{body}_valid"] = np.bool_(s is not None and s.valid)
            self.disk.append_raw(stream, sample)

    def finalize_meta(self, *, with_mocap: bool, clock_jumps: int, extra: dict[str, Any]) -> None:
        """Put the recorder's marks (tags, notes), counters and ``extra`` in the episode's metadata."""
        meta = self.writer.meta
        tags = [*meta.tags, *(t for t in self.tags if t not in meta.tags)]
        notes = "\n".join(n for n in (meta.notes, *self.notes) if n)
        losses = self.losses()
        stats = {
            "frames": self.writer.n_frames,
            "dropped_frames": losses.total,
            "frames_lost": losses.model_dump(),
            "late_ticks": self.late,
            "pose_valid_fraction": (self.valid / self.frames) if self.frames and with_mocap else None,
            "clock_jumps": clock_jumps,
            "mocap_restarts": self.mocap_restarts,
        }
        merged = {**meta.extra, "recording": stats, **extra}
        self.writer.meta = meta.model_copy(update={"tags": tags, "notes": notes, "extra": merged})


def minutes_recorded(store: EpisodeStore, object_name: str | None) -> float:
    """Minutes of active committed episodes of ``object_name`` in ``store`` (0 for ``None``)."""
    if object_name is None:
        return 0.0
    metas = store.episode_metas()
    return sum((m.duration_s or 0.0) for m in metas if m.object == object_name and m.is_active) / 60.0


def disk_free_gb(path: str | Path) -> float | None:
    """Free space (GB) where ``path`` lives; ``None`` when it cannot be read."""
    try:
        return shutil.disk_usage(path).free / 1e9
    except OSError:
        return None
