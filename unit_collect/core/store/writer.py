"""The live-episode writer returned by :meth:`EpisodeStore.begin_episode`.

Usage (a recorder at 10 Hz)::

    with store.begin_episode(EpisodeMeta(object="allen_key", operator="ana")) as ep:
        for frame in frames:
            ep.append({"tactile_image": img, "6Dpose": pose, "timestamp": t, "pose_valid": ok})
            ep.append_raw("mocap", {"t_exposure": te, "pose": p, "valid": v})  # any rate

A clean exit commits the episode; an exception aborts it (nothing committed). ``commit()`` and
``abort()`` may also be called directly and are safe to call twice. Frames are buffered and written
every ``flush_frames`` frames (raw samples at the same time), past the arrays' published length where
no reader looks (:mod:`unit_collect.core.store.table`); after each flush the progress record
(``<dataset>/.unit_collect_writing.json``) says how many frames are complete, so a writer killed
mid-episode loses at most the frames since the last flush: the next ``open(mode="a")`` commits the rest
as an episode with ``recovered=True``. The commit publishes the episode in one atomic step.

:func:`write_episode` writes a whole episode at once (``EpisodeStore.add_episode``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from unit_collect.core import conventions as cv
from unit_collect.core.store.errors import FrameError, StoreWriteError, WriterStateError
from unit_collect.core.store.meta import EpisodeMeta
from unit_collect.core.store.schema import KeySpec, coerce, coerce_block
from unit_collect.core.store.table import ArrayTable, store_write_failed

logger = logging.getLogger(__name__)


class EpisodeWriter:
    """Appends frames of one episode to a store's :class:`ArrayTable`; commit or abort to finish."""

    def __init__(
        self, table: ArrayTable, meta: EpisodeMeta, *, flush_frames: int = 8, recoverable: bool = True
    ):
        if flush_frames < 1:
            raise ValueError(f"flush_frames must be >= 1, got {flush_frames}")
        if table.dirty:
            table.drop_staged()
        self._store = table
        self.meta = meta
        self._flush_frames = int(flush_frames)
        # False for copies (merge): a crash drops the partial copy instead of recovering it.
        self._recoverable = recoverable
        self._start = table.n_frames
        self._specs: dict[str, KeySpec] | None = None
        self._buffer: list[dict[str, np.ndarray]] = []
        self._flushed = 0
        self._raw_specs: dict[str, dict[str, KeySpec]] = {}
        self._raw_buffer: dict[str, list[dict[str, np.ndarray]]] = {}  # blocks of (S, ...) rows
        self._raw_flushed: dict[str, int] = {}
        self._raw_start: dict[str, int] = {}
        self._first_ts: float | None = None
        self._last_ts: float | None = None
        self._index: int | None = None
        self._state = "open"  # open -> committed | aborted | failed
        # Recorded before anything is written, so a crash at any point is noticed by the next open.
        table.write_progress(self._progress_record())

    # ------------------------------------------------------------------ state
    @property
    def finished(self) -> bool:
        """True once committed, aborted or failed."""
        return self._state != "open"

    @property
    def n_frames(self) -> int:
        """Frames appended so far (flushed or buffered)."""
        return self._flushed + len(self._buffer)

    @property
    def index(self) -> int | None:
        """The committed episode's index (``None`` until committed)."""
        return self._index

    def _where(self) -> str:
        return f"episode {self.meta.uuid} frame {self.n_frames} in {self._store.zarr_dir}"

    def _require_open(self) -> None:
        if self._state != "open":
            raise WriterStateError(f"episode {self.meta.uuid} was already {self._state}; begin a new episode")

    # ------------------------------------------------------------------ appending
    def append(self, frame: Mapping[str, Any]) -> int:
        """Add one frame (a dict with the same keys every time); returns its index in the episode.

        Raises :class:`FrameError` for a missing/unknown key or a wrong shape/dtype; the episode stays
        open and the bad frame is not added.
        """
        self._require_open()
        where = self._where()
        store = self._store
        if self._specs is None:
            specs = store.schema_for(frame, where)
            rows = {k: coerce(k, frame[k], specs[k], where) for k in specs}
            self._guard(lambda: store.ensure_arrays(specs))
            self._specs = specs
        else:
            given, have = set(frame), set(self._specs)
            if given != have:
                unknown, missing = sorted(given - have), sorted(have - given)
                raise FrameError(
                    f"{where}: key set differs from the episode's first frame"
                    f"{f'; unknown {unknown}' if unknown else ''}{f'; missing {missing}' if missing else ''}"
                )
            rows = {k: coerce(k, frame[k], self._specs[k], where) for k in self._specs}
        if cv.TIMESTAMP_KEY in rows:
            t = float(rows[cv.TIMESTAMP_KEY])
            self._first_ts = t if self._first_ts is None else self._first_ts
            self._last_ts = t
        self._buffer.append(rows)
        if len(self._buffer) >= self._flush_frames:
            self.flush()
        return self.n_frames - 1

    def append_raw(self, stream: str, sample: Mapping[str, Any]) -> None:
        """Add one sample of a raw stream recorded at its own rate (e.g. ``"mocap"``).

        Every sample of a stream has the same fields (e.g. ``t_exposure``, ``pose``, ``valid``); they
        are stored in ``raw/<stream>/data/<field>`` with the stream's own episode ends.
        """
        self._require_open()
        where = f"{self._where()} (raw {stream!r})"
        specs = self._raw_stream(stream, sample, where)
        if set(sample) != set(specs):
            raise FrameError(f"{where}: fields {sorted(sample)}, expected {sorted(specs)}")
        row = {k: coerce(f"{stream}/{k}", sample[k], specs[k], where)[None] for k in specs}
        self._raw_buffer[stream].append(row)

    def extend_raw(self, stream: str, samples: Mapping[str, Any]) -> None:
        """Add many samples of a raw stream at once: each field maps to an ``(S, ...)`` array."""
        self._require_open()
        where = f"{self._where()} (raw {stream!r})"
        blocks = {k: np.asarray(v) for k, v in samples.items()}
        lengths = {k: (v.shape[0] if v.ndim else -1) for k, v in blocks.items()}
        if not blocks or len(set(lengths.values())) != 1 or min(lengths.values()) < 0:
            raise FrameError(f"{where}: every field needs the same number of samples, got {lengths}")
        if next(iter(lengths.values())) == 0:
            return
        specs = self._raw_stream(stream, {k: v[0] for k, v in blocks.items()}, where)
        if set(blocks) != set(specs):
            raise FrameError(f"{where}: fields {sorted(blocks)}, expected {sorted(specs)}")
        self._raw_buffer[stream].append(
            {k: coerce_block(f"{stream}/{k}", blocks[k], specs[k], where) for k in specs}
        )

    def _raw_stream(self, stream: str, sample: Mapping[str, Any], where: str) -> dict[str, KeySpec]:
        """The field specs of ``stream``, creating the stream on its first sample."""
        if stream not in self._raw_specs:
            specs = self._store.raw_specs(stream, sample, where)
            self._guard(lambda: self._store.ensure_raw(stream, specs))
            self._raw_specs[stream] = specs
            self._raw_buffer[stream] = []
            self._raw_flushed[stream] = 0
            self._raw_start[stream] = self._store.raw_committed(stream)
        return self._raw_specs[stream]

    def flush(self) -> None:
        """Write buffered frames and raw samples to disk and record the progress."""
        self._require_open()
        store = self._store
        if self._buffer:
            block = {k: np.stack([r[k] for r in self._buffer]) for k in self._specs or {}}
            what = f"writing frames {self._flushed}..{self.n_frames - 1} of episode {self.meta.uuid}"
            self._guard(lambda: store.write_rows(self._start + self._flushed, block, what))
            self._flushed += len(self._buffer)
            self._buffer.clear()
        for stream, blocks in self._raw_buffer.items():
            if not blocks:
                continue
            block = {k: np.concatenate([b[k] for b in blocks]) for k in self._raw_specs[stream]}
            at = self._raw_start[stream] + self._raw_flushed[stream]
            self._guard(lambda s=stream, b=block, a=at: store.write_raw_rows(s, a, b, f"writing raw {s!r}"))
            self._raw_flushed[stream] += len(next(iter(block.values())))
            blocks.clear()
        self._guard(lambda: store.write_progress(self._progress_record()))

    def _progress_record(self, final: EpisodeMeta | None = None) -> dict[str, Any]:
        """What the next open needs to recover this episode's flushed frames after a crash (``final``:
        the complete record at commit, so a crash during the publish still commits it whole)."""
        record = {
            "kind": "live" if self._recoverable else "bulk",
            "uuid": self.meta.uuid,
            "pid": os.getpid(),
            "start": self._start,
            "frames": self._flushed,
            "raw": {s: {"start": self._raw_start[s], "samples": n} for s, n in self._raw_flushed.items()},
            "meta": self.meta.to_json(),
            "arrays": self._store.pending_arrays,  # .zarray of arrays this write made (not published yet)
        }
        if final is not None:
            record["final"] = final.to_json()
        return record

    def _guard(self, fn: Any) -> Any:
        """Run a write; on a disk error abort the episode and say that committed data is intact."""
        try:
            return fn()
        except StoreWriteError as exc:
            message = (
                f"{exc.strerror}; episode {self.meta.uuid} ({self.n_frames} frames) was not committed, "
                f"the {self._store.n_episodes} committed episodes in {self._store.zarr_dir} are intact"
            )
            self._fail()
            raise type(exc)(exc.errno, message) from exc

    def _fail(self) -> None:
        self._state = "failed"
        self._buffer.clear()
        self._store.rollback()

    # ------------------------------------------------------------------ finishing
    def commit(self) -> int | None:
        """Flush and commit the episode; returns its index (``None`` if it had no frames, in which case
        nothing is stored). Safe to call twice: the second call returns the same index."""
        if self._state == "committed":
            return self._index
        self._require_open()
        if self.n_frames == 0:
            logger.warning("episode %s has no frames: nothing committed", self.meta.uuid)
            self._state = "committed"
            self._store.rollback()  # arrays it made for its first frame go too
            return None
        self.flush()
        duration, rate = None, None
        if self._first_ts is not None and self._last_ts is not None and self._last_ts >= self._first_ts:
            duration = self._last_ts - self._first_ts
            rate = (self.n_frames - 1) / duration if duration > 0 else None
        meta = with_counts(self.meta, self._flushed, self._raw_flushed, duration, rate)
        if self._recoverable:
            self._guard(lambda: self._store.write_progress(self._progress_record(final=meta)))
        self._index = self._guard(lambda: self._store.commit(meta))
        self.meta = meta
        self._state = "committed"
        self._store.write_progress(None)
        logger.info("committed episode %d (%s, %d frames)", self._index, meta.uuid, meta.n_frames)
        return self._index

    def abort(self) -> None:
        """Drop the episode: nothing of it is committed (safe to call twice, no-op after commit)."""
        if self._state != "open":
            return
        self._state = "aborted"
        self._buffer.clear()
        self._store.rollback()
        logger.info("aborted episode %s (%d frames dropped)", self.meta.uuid, self.n_frames)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: Any) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def measured_timing(timestamps: np.ndarray | None) -> tuple[float | None, float | None]:
    """``(duration_s, rate_hz)`` from capture timestamps, or ``(None, None)`` if they cannot say."""
    if timestamps is None or len(timestamps) < 2:
        return (0.0, None) if timestamps is not None and len(timestamps) == 1 else (None, None)
    duration = float(timestamps[-1] - timestamps[0])
    if not np.isfinite(duration) or duration <= 0:
        return None, None
    return duration, (len(timestamps) - 1) / duration


def with_counts(
    meta: EpisodeMeta,
    n_frames: int,
    raw_counts: Mapping[str, int],
    duration: float | None,
    rate: float | None,
    **updates: Any,
) -> EpisodeMeta:
    """``meta`` with the store-measured fields filled in (validated again, e.g. the trim range)."""
    data = meta.model_dump()
    data.update(n_frames=n_frames, raw_samples={s: n for s, n in raw_counts.items() if n}, **updates)
    if duration is not None:
        data["duration_s"] = duration
    if rate is not None:
        data["rate_hz"] = rate
    return EpisodeMeta.model_validate(data)


def write_episode(
    table: ArrayTable,
    meta: EpisodeMeta,
    arrays: Mapping[str, Any],
    raw: Mapping[str, Mapping[str, Any]] | None = None,
) -> int:
    """Write a whole episode (``(T, ...)`` arrays per key, ``(S, ...)`` fields per raw stream), stage it
    and commit it; returns its index. An interrupted call commits nothing."""
    where = f"episode {meta.uuid} for {table.zarr_dir}"
    if not arrays:
        raise FrameError(f"{where}: no arrays given")
    blocks = {k: np.asarray(v) for k, v in arrays.items()}
    lengths = {k: (v.shape[0] if v.ndim else -1) for k, v in blocks.items()}
    n = next(iter(lengths.values()))
    if n < 1 or any(v != n for v in lengths.values()):
        raise FrameError(f"{where}: every array needs the same number of frames >= 1, got {lengths}")
    specs = table.schema_for({k: v[0] for k, v in blocks.items()}, where)
    block = {k: coerce_block(k, blocks[k], specs[k], where) for k in specs}
    raw_blocks = {s: {f: np.asarray(v) for f, v in fields.items()} for s, fields in (raw or {}).items()}
    raw_specs = {}
    for stream, fields in raw_blocks.items():
        counts = {f: (v.shape[0] if v.ndim else -1) for f, v in fields.items()}
        if len(set(counts.values())) != 1 or min(counts.values()) < 0:
            raise FrameError(f"{where}: raw stream {stream!r} fields need the same length, got {counts}")
        if next(iter(counts.values())) > 0:
            raw_specs[stream] = table.raw_specs(stream, {f: v[0] for f, v in fields.items()}, where)
    raw_rows = {
        s: {f: coerce_block(f"{s}/{f}", raw_blocks[s][f], spec[f], where) for f in spec}
        for s, spec in raw_specs.items()
    }
    if table.dirty:
        table.drop_staged()
    start = table.n_frames
    table.write_progress({"kind": "bulk", "uuid": meta.uuid, "start": start, "pid": os.getpid()})
    try:
        table.ensure_arrays(specs)
        table.write_rows(start, block, f"writing episode {meta.uuid} to {table.zarr_dir}")
        raw_counts = {}
        for stream, rblock in raw_rows.items():
            table.ensure_raw(stream, raw_specs[stream])
            table.write_raw_rows(stream, table.raw_committed(stream), rblock, f"writing raw {stream!r}")
            raw_counts[stream] = len(next(iter(rblock.values())))
        duration, rate = measured_timing(block.get(cv.TIMESTAMP_KEY))
        index = table.commit(with_counts(meta, n, raw_counts, duration, rate))
    except BaseException as exc:
        table.rollback()
        if isinstance(exc, StoreWriteError):
            raise store_write_failed(exc, table.n_episodes) from exc
        raise
    table.write_progress(None)
    return index
