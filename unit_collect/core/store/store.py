"""The episode store: a diffusion_policy-style replay buffer in zarr format 2 (docs/data-format.md).

Layout of ``<dataset>/replay_buffer.zarr``::

    .zattrs                      root attributes (plain JSON): "unit_collect" (format record),
                                 "conventions", "episodes" (one EpisodeMeta dict per episode),
                                 plus user attributes (e.g. the frozen split, see get_attr/set_attr)
    data/<key>                   (N, ...) arrays, all episodes concatenated along time
    meta/episode_ends            (E,) int64 cumulative exclusive ends
    raw/<stream>/data/<field>    samples of a stream at its own rate (e.g. mocap at 240 Hz)
    raw/<stream>/meta/episode_ends

Commit protocol (crash safety, and peers' view at every moment): the rows of a write in flight are
staged past each array's published length, where no zarr reader looks; the commit publishes the new
records, every array's length and ``meta/episode_ends`` in one atomic step (a link flip, see
:mod:`unit_collect.core.store.publish`). While a write is in flight ``<dataset>/
.unit_collect_writing.json`` records it; the next ``open(mode="a")`` recovers a live episode's flushed
frames as an episode marked ``recovered`` (or drops a partial bulk write) and deletes staged chunks.

This class is a facade: the state and every write live in the array table
(:mod:`unit_collect.core.store.table`), handed to the writer (:mod:`~unit_collect.core.store.writer`),
recovery (:mod:`~unit_collect.core.store.recovery`), edits (:mod:`~unit_collect.core.store.edits`),
verify (:mod:`~unit_collect.core.store.verify`) and maintenance (:mod:`~unit_collect.core.store.maintenance`).

Reading API for other modules (stable):

- ``store.n_episodes``, ``store.keys``, ``store.episode_meta(i)``, ``store.episode_metas()``
- ``store.active_episodes() -> list[int]``: indices that splits and loaders use (not soft-deleted,
  status ``valid``). Deleted and rejected episodes keep their index and data until ``compact()``.
- ``store.episode_slice(i) -> slice``: the episode's frames (after its trim) as global frame indices.
- ``store.read_frames(key, indices, out=None) -> np.ndarray``: rows at global frame ``indices`` (any
  order, repeats allowed), ``(len(indices), *frame_shape)``; decodes chunk files directly (fast path),
  safe to call from several threads or DataLoader workers (the store pickles in read mode).
- ``store.episode(i, keys=None) -> Episode`` (arrays of the trimmed range + meta),
  ``store.raw(stream, i) -> dict[str, np.ndarray]``.
- ``store.required_keys`` (the key set new frames must have, ``None`` while any is accepted),
  ``store.check_complete()`` (raises if an array holds fewer rows than the episodes claim).
- Episode ids: an index ``0 <= i < n_episodes`` (negative ones are refused) or a uuid.
- ``store.get_attr(key, default)``, ``store.set_attr(key, value)``, ``store.del_attr(key)``,
  ``store.attrs`` (a copy of all of them): JSON user attributes in the root ``.zattrs`` (written
  atomically), for e.g. the frozen split.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from unit_collect.core import conventions as cv
from unit_collect.core.store import codecs, edits, recovery
from unit_collect.core.store.chunks import write_error
from unit_collect.core.store.errors import ReadOnlyStoreError, StoreError, StoreExistsError
from unit_collect.core.store.layout import (
    FORMAT_NAME,
    FORMAT_VERSION,
    RESERVED_ATTRS,
    ZARR_NAME,
    Mode,
    check_is_store,
    resolve_zarr_path,
    restore_if_interrupted_compact,
)
from unit_collect.core.store.lock import WriterLock
from unit_collect.core.store.maintenance import (
    MergeReport,
    StoreInfo,
    check_mergeable,
    compact_store,
    merge_store,
    store_info,
)
from unit_collect.core.store.meta import EpisodeMeta
from unit_collect.core.store.reads import EpisodeId
from unit_collect.core.store.schema import KeySpec
from unit_collect.core.store.table import ArrayTable
from unit_collect.core.store.verify import VerifyReport, verify_store
from unit_collect.core.store.writer import EpisodeWriter, write_episode

logger = logging.getLogger(__name__)

__all__ = ["ZARR_NAME", "Episode", "EpisodeId", "EpisodeStore", "Mode"]


@dataclass
class Episode:
    """One episode read from the store: its arrays (trimmed range) and metadata."""

    index: int
    meta: EpisodeMeta
    data: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.data[key]

    def __len__(self) -> int:
        return next(iter(self.data.values())).shape[0] if self.data else 0


def _as_meta(meta: EpisodeMeta | Mapping[str, Any] | None) -> EpisodeMeta:
    if meta is None:
        return EpisodeMeta()
    if isinstance(meta, EpisodeMeta):
        return meta.model_copy(deep=True)
    return EpisodeMeta.model_validate(dict(meta))


class EpisodeStore:
    """Episodes of tactile frames (and any per-frame keys) in a zarr-format-2 replay buffer.

    Make one with :meth:`create` or :meth:`open` (the constructor only sets fields). ``mode="a"`` takes
    the one-writer lock for the store's lifetime (release it with :meth:`close` or a ``with`` block).
    """

    def __init__(
        self,
        dataset_dir: Path,
        zarr_dir: Path,
        mode: Mode,
        *,
        durable: bool = True,
        lock: WriterLock | None = None,
    ):
        self.table = ArrayTable(dataset_dir, zarr_dir, mode, durable=durable)
        self._lock = lock

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        dataset_dir: str | os.PathLike,
        *,
        image_codec: codecs.ImageCodecName = "lossless",
        jpeg_quality: int = 95,
        exist_ok: bool = False,
        conventions: Mapping[str, Any] | None = None,
        durable: bool = True,
    ) -> EpisodeStore:
        """Make an empty store at ``<dataset_dir>/replay_buffer.zarr`` and open it for writing.

        ``image_codec``: ``"lossless"`` (default, Blosc lz4 + bit-shuffle: fast reads), ``"zstd"``
        (smaller, slower reads), ``"lz4"`` (diffusion_policy's) or ``"jpeg"`` (lossy), see
        :mod:`unit_collect.core.store.codecs`. ``conventions`` overrides fields of
        :func:`unit_collect.core.conventions.conventions_attrs` (e.g. ``{"color_order": "RGB"}``).
        ``durable=True`` flushes data to the disk (``os.sync``) before each commit, so a power cut
        cannot lose a committed episode either; a killed process never can.
        With ``exist_ok=True`` an existing store is opened instead (its codec is kept).
        """
        codecs.image_compressor(image_codec, jpeg_quality=jpeg_quality)  # validates the choice
        dataset, zdir = resolve_zarr_path(dataset_dir)
        if zdir.exists():
            if exist_ok:
                return cls.open(dataset, mode="a", durable=durable)
            raise StoreExistsError(
                f"{zdir} already exists: open it with EpisodeStore.open({str(dataset)!r}, mode='a') "
                "or pass exist_ok=True"
            )
        try:
            dataset.mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError) as exc:
            in_the_way = next((p for p in (dataset, *dataset.parents) if p.exists()), dataset)
            raise StoreExistsError(
                f"cannot create a store at {dataset}: {in_the_way} is a file, not a directory"
            ) from exc
        lock = WriterLock(dataset)
        lock.acquire()
        store = cls(dataset, zdir, "a", durable=durable, lock=lock)
        attrs = {
            "unit_collect": {
                "format": FORMAT_NAME,
                "version": FORMAT_VERSION,
                "created": datetime.now(timezone.utc).isoformat(),
                "image_codec": image_codec,
                "jpeg_quality": jpeg_quality,
            },
            "conventions": cv.conventions_attrs(**dict(conventions or {})),
            "episodes": [],
        }
        try:
            store.table.create(attrs)
        except OSError as exc:
            lock.release()
            raise write_error(exc, f"creating {zdir}") from exc
        logger.info("created episode store %s (image codec %s)", zdir, image_codec)
        return store

    @classmethod
    def open(cls, dataset_dir: str | os.PathLike, mode: Mode = "r", *, durable: bool = True) -> EpisodeStore:
        """Open a store (ours or one written by diffusion_policy/UniT code).

        ``mode="r"`` reads without locking and never writes; ``mode="a"`` takes the writer lock and
        first repairs what a crashed writer left (see the module docstring).
        """
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        dataset, zdir = resolve_zarr_path(dataset_dir)
        check_is_store(dataset, zdir, mode)
        store = cls(dataset, zdir, mode, durable=durable)
        if mode == "a":
            if not os.access(zdir if zdir.exists() else dataset, os.W_OK):
                raise ReadOnlyStoreError(f"{zdir} is not writable by this user; open it with mode='r'")
            store._lock = WriterLock(dataset)
            store._lock.acquire()
            restore_if_interrupted_compact(dataset, zdir)
        try:
            store.table.load()
            if mode == "a":
                recovery.repair(store.table)
        except BaseException:
            store.close()
            raise
        return store

    def __getstate__(self) -> dict[str, Any]:
        if self.mode != "r":
            raise StoreError(
                "only a store opened with mode='r' can be pickled (e.g. into DataLoader workers)"
            )
        return {"dataset_dir": self.path, "zarr_dir": self.zarr_path, "durable": self.table.durable}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["dataset_dir"], state["zarr_dir"], "r", durable=state["durable"])  # type: ignore[misc]
        self.table.load()

    def close(self) -> None:
        """Abort a live writer that was not committed and release the writer lock (safe to call twice)."""
        writer = self.table.writer
        if writer is not None and not writer.finished:
            logger.warning("closing %s with an uncommitted episode: aborting it", self.zarr_path)
            writer.abort()
        if self._lock is not None:
            self._lock.release()
            self._lock = None
        self.table.closed = True

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"EpisodeStore({str(self.path)!r}, mode={self.mode!r}, episodes={self.n_episodes})"

    # ------------------------------------------------------------------ properties
    @property
    def path(self) -> Path:
        """The dataset directory (holds ``replay_buffer.zarr``)."""
        return self.table.dataset_dir

    @property
    def zarr_path(self) -> Path:
        """The ``replay_buffer.zarr`` directory."""
        return self.table.zarr_dir

    @property
    def mode(self) -> Mode:
        return self.table.mode

    @property
    def is_native(self) -> bool:
        """True if written by UniT Collect (has our metadata); False for plain replay buffers."""
        return self.table.native

    @property
    def n_episodes(self) -> int:
        """Committed episodes, including soft-deleted and rejected ones."""
        return self.table.n_episodes

    @property
    def n_frames(self) -> int:
        """Committed frames (``episode_ends[-1]``), including those of deleted episodes."""
        return self.table.n_frames

    @property
    def episode_ends(self) -> np.ndarray:
        """``(n_episodes,)`` int64 cumulative exclusive ends of the committed episodes (a copy)."""
        return self.table.ends.copy()

    @property
    def keys(self) -> list[str]:
        """The per-frame keys (``data/*`` arrays), sorted."""
        return self.table.keys

    @property
    def raw_streams(self) -> list[str]:
        """Names of the raw streams (``raw/<stream>``), sorted."""
        return self.table.raw_streams

    @property
    def conventions(self) -> dict[str, Any] | None:
        """The conventions recorded at creation, or ``None`` for a store that does not record them."""
        return self.table.attrs.get("conventions")

    @property
    def image_codec(self) -> str:
        """The image codec new image arrays get (``"lossless"`` unless chosen at creation)."""
        return self.table.image_codec

    @property
    def required_keys(self) -> list[str] | None:
        """The key set every new frame must have (sorted), or ``None`` while any key set is accepted
        (one of our stores without frames). A recorder can check it before it starts."""
        return self.keys if self.table.has_schema() else None

    def spec(self, key: str) -> KeySpec:
        """Per-frame shape and dtype of ``key``."""
        return self.table.spec(key)

    def zarr_array(self, key: str) -> zarr.Array:
        """A fresh read-only zarr handle on ``data/<key>`` (its committed rows: the length peers see)."""
        self.table.array(key)
        return zarr.open_array(store=str(self.zarr_path), path=f"data/{key}", mode="r", zarr_format=2)

    # ------------------------------------------------------------------ episodes and reads
    def episode_meta(self, episode: EpisodeId) -> EpisodeMeta:
        """Metadata of one episode (a copy: change it with :meth:`relabel`)."""
        return self.table.metas[self.table.index(episode)].model_copy(deep=True)

    def episode_metas(self) -> list[EpisodeMeta]:
        """Metadata of every committed episode, in order (copies)."""
        return [m.model_copy(deep=True) for m in self.table.metas]

    def active_episodes(self) -> list[int]:
        """Indices of episodes to train on: not soft-deleted and status ``valid``."""
        return [i for i, m in enumerate(self.table.metas) if m.is_active]

    def episode_range(self, episode: EpisodeId) -> slice:
        """All stored frames of an episode (ignoring its trim) as a global slice."""
        return self.table.episode_range(episode)

    def episode_slice(self, episode: EpisodeId) -> slice:
        """The episode's frames after its trim, as a global slice (what readers should use)."""
        return self.table.episode_slice(episode)

    def episode(self, episode: EpisodeId, keys: Iterable[str] | None = None) -> Episode:
        """Arrays (trimmed range) and metadata of one episode; ``keys`` limits which arrays are read."""
        i = self.table.index(episode)
        sl = self.episode_slice(i)
        wanted = list(keys) if keys is not None else self.keys
        data = {k: self.read_range(k, sl.start, sl.stop) for k in wanted}
        return Episode(index=i, meta=self.episode_meta(i), data=data)

    def raw(self, stream: str, episode: EpisodeId) -> dict[str, np.ndarray]:
        """All samples of raw ``stream`` recorded during an episode (empty arrays if none)."""
        return self.table.raw(stream, episode)

    def read_frames(
        self, key: str, indices: Sequence[int] | np.ndarray, *, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Rows of ``data/<key>`` at global frame ``indices``: ``(len(indices), *frame_shape)``.

        Decodes chunk files directly (each needed chunk once per call) instead of going through
        zarr's indexing: ~2.7x the rate per CPU-second for 1-frame image chunks, and free of zarr's
        per-call thread hop. ``out`` may be a preallocated array of that shape and dtype. Indices
        must lie in ``[0, n_frames)`` (committed frames; use :meth:`episode_slice` for an episode's).
        A chunk file missing in one of our stores raises :class:`CorruptStoreError` naming it.
        """
        return self.table.read_frames(key, indices, out)

    def read_range(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows ``[start, stop)`` of ``data/<key>`` (global frame indices, within the committed frames)."""
        return self.table.read_range(key, start, stop)

    def check_complete(self) -> None:
        """Raise :class:`CorruptStoreError` naming every array (data and raw) that holds fewer rows
        than the committed episodes claim; cheap (reads no chunk), works on read-only stores."""
        self.table.check_complete()

    # ------------------------------------------------------------------ attributes
    @property
    def attrs(self) -> dict[str, Any]:
        """The user attributes (a copy; change them with :meth:`set_attr` / :meth:`del_attr`)."""
        return json.loads(json.dumps({k: v for k, v in self.table.attrs.items() if k not in RESERVED_ATTRS}))

    def get_attr(self, key: str, default: Any = None) -> Any:
        """A user attribute from the root ``.zattrs`` (e.g. ``"split"``), or ``default``."""
        return self.table.attrs.get(key, default)

    def set_attr(self, key: str, value: Any) -> None:
        """Set a JSON-serialisable user attribute; the root ``.zattrs`` is replaced atomically."""
        edits.set_attr(self.table, key, value)

    def del_attr(self, key: str) -> None:
        """Remove a user attribute (no error if absent)."""
        edits.del_attr(self.table, key)

    # ------------------------------------------------------------------ writing episodes
    def add_episode(
        self,
        arrays: Mapping[str, Any],
        meta: EpisodeMeta | Mapping[str, Any] | None = None,
        *,
        raw: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> int:
        """Write a whole episode at once and commit it; returns its index.

        ``arrays`` maps each key to a ``(T, ...)`` array (every key the same ``T >= 1``); ``raw`` maps
        a stream name to its fields, each ``(S, ...)``. An interrupted call commits nothing.
        """
        self.table.require_writable()
        self.table.require_no_writer()
        meta = _as_meta(meta)
        self.table.check_new_uuid(meta.uuid)
        return write_episode(self.table, meta, arrays, raw)

    def begin_episode(
        self, meta: EpisodeMeta | Mapping[str, Any] | None = None, *, flush_frames: int = 8
    ) -> EpisodeWriter:
        """Start a live episode; returns an :class:`~unit_collect.core.store.writer.EpisodeWriter`.

        Use it as ``with store.begin_episode(meta) as ep: ep.append(frame)``: a clean exit commits,
        an exception aborts. Frames reach the disk every ``flush_frames`` frames; a crash loses at most
        the frames since the last flush (the rest are recovered on the next open).
        """
        self.table.require_writable()
        self.table.require_no_writer()
        meta = _as_meta(meta)
        self.table.check_new_uuid(meta.uuid)
        self.table.writer = EpisodeWriter(self.table, meta, flush_frames=flush_frames)
        return self.table.writer

    def discard_last(self) -> EpisodeMeta:
        """Remove the last committed episode for good (e.g. to re-record it); returns its metadata."""
        return edits.discard_last(self.table)

    # ------------------------------------------------------------------ editing metadata
    def delete(self, episodes: EpisodeId | Iterable[EpisodeId]) -> None:
        """Soft-delete episodes: hidden from :meth:`active_episodes`, data kept until :meth:`compact`."""
        edits.set_deleted(self.table, episodes, True)

    def undelete(self, episodes: EpisodeId | Iterable[EpisodeId]) -> None:
        """Reverse :meth:`delete` (possible until :meth:`compact`)."""
        edits.set_deleted(self.table, episodes, False)

    def trim(self, episode: EpisodeId, start: int, stop: int | None = None) -> None:
        """Keep frames ``[start, stop)`` of an episode (relative to its stored frames, untrimmed).

        Non-destructive until :meth:`compact`; ``trim(i, 0, None)`` restores the full episode.
        """
        edits.trim(self.table, episode, start, stop)

    def relabel(self, episode: EpisodeId, **fields: Any) -> EpisodeMeta:
        """Change metadata fields of an episode (e.g. ``status="rejected"``, ``object="ball"``)."""
        return self.episode_meta(edits.relabel(self.table, episode, fields))

    # ------------------------------------------------------------------ compact, merge, verify
    def compact(self, *, drop_rejected: bool = False) -> int:
        """Rewrite the store without soft-deleted episodes (and rejected ones if asked), with trims
        applied; returns how many episodes were removed. Attributes (e.g. a saved split) are kept.

        The new copy is built beside the old one and swapped in atomically (two renames where the
        system cannot swap; a crash in between is undone on the next open).
        """
        self.table.require_writable()
        self.table.require_no_writer()
        removed = compact_store(self.table, drop_rejected=drop_rejected)
        self.table.load()
        return removed

    def check_mergeable(self, other: EpisodeStore) -> None:
        """Raise :class:`IncompatibleStoreError` (or :class:`StoreError` for the store itself) unless
        ``merge(other)`` can append ``other``'s episodes; writes nothing, works on read-only stores.

        Run it over every source first (and over the sources against each other when this store is
        still empty) so a merge of several stores either starts or changes nothing.
        """
        check_mergeable(self.table, other.table)

    def merge(self, other: EpisodeStore | str | os.PathLike) -> MergeReport:
        """Append ``other``'s episodes (not soft-deleted, uuid not already here, trims applied) with
        their metadata and raw streams; returns a
        :class:`~unit_collect.core.store.maintenance.MergeReport`."""
        self.table.require_writable()
        self.table.require_no_writer()
        src = other if isinstance(other, EpisodeStore) else EpisodeStore.open(other, mode="r")
        try:
            return merge_store(self.table, src.table)
        finally:
            if src is not other:
                src.close()

    def verify(self, *, decode: bool = True) -> VerifyReport:
        """Check the store's consistency (and decode every committed chunk unless ``decode=False``);
        returns a :class:`~unit_collect.core.store.verify.VerifyReport` that names each problem."""
        return verify_store(self.table, decode=decode)

    def info(self) -> StoreInfo:
        """A summary (:class:`~unit_collect.core.store.maintenance.StoreInfo`) for
        ``unit-collect store info``."""
        return store_info(self.table)
