"""The episode store: a diffusion_policy-style replay buffer in zarr format 2 (docs/data-format.md).

Layout of ``<dataset>/replay_buffer.zarr``::

    .zattrs                      root attributes (plain JSON): "unit_collect" (format record),
                                 "conventions", "episodes" (one EpisodeMeta dict per episode),
                                 plus user attributes (e.g. the frozen split, see get_attr/set_attr)
    data/<key>                   (N, ...) arrays, all episodes concatenated along time
    meta/episode_ends            (E,) int64 cumulative exclusive ends
    raw/<stream>/data/<field>    samples of a stream at its own rate (e.g. mocap at 240 Hz)
    raw/<stream>/meta/episode_ends

Commit protocol (crash safety): frames are written first; the commit point of an episode is the
atomic replace of the root ``.zattrs`` with the episode's metadata (which records its ``n_frames``);
``meta/episode_ends`` is rewritten right after. While a write is in flight ``<dataset>/
.unit_collect_writing.json`` records it; the next ``open(mode="a")`` recovers a live episode's flushed
frames as an episode marked ``recovered`` (or drops a partial bulk write) and truncates every array
back to the committed length.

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

import hashlib
import json
import logging
import os
import shutil
import uuid as uuid_lib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zarr

from unit_collect.core import conventions as cv
from unit_collect.core.store import codecs
from unit_collect.core.store.chunks import (
    PARTIAL_SUFFIX,
    ArrayHandle,
    open_handle,
    remove_partial_files,
    write_error,
    write_file_atomic,
)
from unit_collect.core.store.errors import (
    CorruptStoreError,
    EpisodeNotFoundError,
    FrameError,
    IncompatibleStoreError,
    NotAStoreError,
    ReadOnlyStoreError,
    StoreError,
    StoreExistsError,
    StoreWriteError,
    count_noun,
)
from unit_collect.core.store.lock import WriterLock
from unit_collect.core.store.meta import STORE_MANAGED_FIELDS, EpisodeMeta
from unit_collect.core.store.schema import KeySpec, coerce_block, spec_for_new_key

logger = logging.getLogger(__name__)

ZARR_NAME = "replay_buffer.zarr"
FORMAT_NAME = "unit-collect-episode-store"
FORMAT_VERSION = 1
WRITING_NAME = ".unit_collect_writing.json"
RESERVED_ATTRS = frozenset({"unit_collect", "conventions", "episodes"})
FOREIGN_UUID_NAMESPACE = uuid_lib.UUID("5b0c0c3e-8a43-4f1e-9d55-2f6f0c1d7a11")
#: Keys with frames up to this size (poses, qpos, actions, timestamps) are hashed whole into plain-store
#: episode uuids; larger ones (images) by their first, middle and last frame (see _content_uuids).
FULL_HASH_FRAME_BYTES = 4096

Mode = Literal["r", "a"]
EpisodeId = int | str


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


def _resolve_zarr_path(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(dataset_dir, zarr_dir)`` for a dataset directory or a path to its ``replay_buffer.zarr``."""
    p = Path(path).expanduser()
    if p.suffix == ".zarr" or ((p / ".zgroup").exists() and not (p / ZARR_NAME).exists()):
        return p.parent, p
    return p, p / ZARR_NAME


def _measured_timing(timestamps: np.ndarray | None) -> tuple[float | None, float | None]:
    """``(duration_s, rate_hz)`` from capture timestamps, or ``(None, None)`` if they cannot say."""
    if timestamps is None or len(timestamps) < 2:
        return (0.0, None) if timestamps is not None and len(timestamps) == 1 else (None, None)
    duration = float(timestamps[-1] - timestamps[0])
    if not np.isfinite(duration) or duration <= 0:
        return None, None
    return duration, (len(timestamps) - 1) / duration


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
        self._dataset_dir = dataset_dir
        self._zarr_dir = zarr_dir
        self._mode: Mode = mode
        self._durable = durable
        self._lock = lock
        self._writer: Any = None  # the live EpisodeWriter, if any
        self._closed = False
        self._meta_list: list[EpisodeMeta] = []
        # (starts, ends, first) while the uuids of episodes known only from episode_ends are not derived
        self._uuids_pending: tuple[np.ndarray, np.ndarray, int] | None = None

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
        dataset, zdir = _resolve_zarr_path(dataset_dir)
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
        try:
            root = zarr.open_group(str(zdir), mode="w-", zarr_format=2)
            root.require_group("data")
            meta = root.require_group("meta")
            meta.create_array("episode_ends", shape=(0,), chunks=(65536,), dtype="int64", compressors=None)
            root.require_group("raw")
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
            write_file_atomic(zdir / ".zattrs", json.dumps(attrs, indent=1).encode(), fsync=durable)
        except OSError as exc:
            lock.release()
            raise write_error(exc, f"creating {zdir}") from exc
        store = cls(dataset, zdir, "a", durable=durable, lock=lock)
        store._load()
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
        dataset, zdir = _resolve_zarr_path(dataset_dir)
        cls._check_is_store(dataset, zdir, mode)
        store = cls(dataset, zdir, mode, durable=durable)
        if mode == "a":
            if not os.access(zdir if zdir.exists() else dataset, os.W_OK):
                raise ReadOnlyStoreError(f"{zdir} is not writable by this user; open it with mode='r'")
            store._lock = WriterLock(dataset)
            store._lock.acquire()
            _restore_if_interrupted_compact(dataset, zdir)
        try:
            store._load()
            if mode == "a":
                store._repair()
        except BaseException:
            store.close()
            raise
        return store

    @staticmethod
    def _check_is_store(dataset: Path, zdir: Path, mode: Mode) -> None:
        if not dataset.exists():
            raise NotAStoreError(f"{dataset} does not exist")
        for path in (dataset, zdir):
            if path.exists() and not path.is_dir():
                raise NotAStoreError(f"{path} is a file, not a dataset directory")
        if not zdir.is_dir():
            # A crash between the two renames of compact() leaves only the backup: open repairs that.
            if (dataset / (ZARR_NAME + ".old")).is_dir():
                if mode == "a":
                    return
                raise NotAStoreError(
                    f"{zdir} is missing after an interrupted compact; open it once with mode='a' to restore"
                )
            raise NotAStoreError(
                f"{dataset} is not an episode store: it has no {ZARR_NAME} inside (record one with "
                f"`unit-collect record` or `unit-collect sim-dataset`, or EpisodeStore.create in Python)"
            )
        if not (zdir / ".zgroup").exists():
            hint = (
                " (a zarr format 3 store? this toolkit reads format 2)"
                if (zdir / "zarr.json").exists()
                else ""
            )
            raise NotAStoreError(f"{zdir} is not a zarr format 2 group: no .zgroup{hint}")
        if not (zdir / "meta" / "episode_ends" / ".zarray").exists():
            raise NotAStoreError(
                f"{zdir} is a zarr group but not a replay buffer: no meta/episode_ends array"
            )

    def __getstate__(self) -> dict[str, Any]:
        if self._mode != "r":
            raise StoreError(
                "only a store opened with mode='r' can be pickled (e.g. into DataLoader workers)"
            )
        return {"dataset_dir": self._dataset_dir, "zarr_dir": self._zarr_dir, "durable": self._durable}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["dataset_dir"], state["zarr_dir"], "r", durable=state["durable"])  # type: ignore[misc]
        self._load()

    def close(self) -> None:
        """Abort a live writer that was not committed and release the writer lock (safe to call twice)."""
        if self._writer is not None and not self._writer.finished:
            logger.warning("closing %s with an uncommitted episode: aborting it", self._zarr_dir)
            self._writer.abort()
        if self._lock is not None:
            self._lock.release()
            self._lock = None
        self._closed = True

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"EpisodeStore({str(self._dataset_dir)!r}, mode={self._mode!r}, episodes={self.n_episodes})"

    # ------------------------------------------------------------------ loading state
    def _load(self) -> None:
        """Read attributes, committed episode ends and array handles from disk."""
        try:
            self._attrs: dict[str, Any] = json.loads((self._zarr_dir / ".zattrs").read_text())
        except FileNotFoundError:
            self._attrs = {}
        except ValueError as exc:
            raise CorruptStoreError(f"{self._zarr_dir / '.zattrs'} is not valid JSON: {exc}") from exc
        self._root = zarr.open_group(
            str(self._zarr_dir), mode="r" if self._mode == "r" else "r+", zarr_format=2
        )
        self._native = isinstance(self._attrs.get("unit_collect"), dict)
        self._uuids_pending = None
        self._arrays: dict[str, ArrayHandle] = {}
        if "data" in self._root:
            for name, arr in self._root["data"].arrays():
                self._arrays[name] = open_handle(arr, self._zarr_dir / "data" / name, f"data/{name}")
        zarr_ends = np.asarray(self._root["meta/episode_ends"][:], dtype=np.int64)
        if self._native:
            try:
                self._metas = [EpisodeMeta.model_validate(d) for d in self._attrs.get("episodes", [])]
            except ValueError as exc:
                raise CorruptStoreError(
                    f"episode metadata in {self._zarr_dir}/.zattrs is invalid: {exc}"
                ) from exc
            lengths = [m.n_frames or 0 for m in self._metas]
            self._ends = np.cumsum(np.asarray(lengths, dtype=np.int64))
            # Episodes appended by other replay-buffer code (e.g. diffusion_policy's ReplayBuffer)
            # extend episode_ends past our records: adopt them rather than lose them.
            n = len(self._ends)
            if (
                len(zarr_ends) > n
                and np.array_equal(zarr_ends[:n], self._ends)
                and not self._writing_path.exists()
            ):
                self._adopt_foreign(zarr_ends, first=n)
        else:
            self._metas = []
            self._ends = np.zeros(0, dtype=np.int64)
            self._adopt_foreign(zarr_ends, first=0)
        self._raw_arrays: dict[str, dict[str, ArrayHandle]] = {}
        if "raw" in self._root:
            for stream, grp in self._root["raw"].groups():
                if stream.endswith(PARTIAL_SUFFIX):
                    continue  # a stream being created (or whose creation a crash interrupted)
                if "data" not in grp or "meta" not in grp or "episode_ends" not in grp["meta"]:
                    raise CorruptStoreError(f"{self._zarr_dir}/raw/{stream} lacks data/ or meta/episode_ends")
                self._raw_arrays[stream] = self._open_raw(stream, grp)

    def _open_raw(self, stream: str, grp: zarr.Group) -> dict[str, ArrayHandle]:
        base = self._zarr_dir / "raw" / stream / "data"
        return {k: open_handle(a, base / k, f"raw/{stream}/data/{k}") for k, a in grp["data"].arrays()}

    def _adopt_foreign(self, zarr_ends: np.ndarray, first: int) -> None:
        """Synthesise metadata for episodes known only from ``meta/episode_ends``."""
        where = f"{self._zarr_dir}/meta/episode_ends"
        if len(zarr_ends) and zarr_ends.min() < 0:
            raise CorruptStoreError(f"{where} has negative entries: {zarr_ends[:20]}")
        if len(zarr_ends) and np.any(np.diff(zarr_ends) < 0):
            raise CorruptStoreError(f"{where} is not non-decreasing: {zarr_ends[:20]}")
        self._warn_short_arrays(int(zarr_ends[-1]) if len(zarr_ends) else 0)
        starts = np.concatenate([[0], zarr_ends[:-1]]).astype(np.int64)
        for i in range(first, len(zarr_ends)):
            n = int(zarr_ends[i] - starts[i])
            self._meta_list.append(EpisodeMeta(n_frames=n, created=datetime(1970, 1, 1, tzinfo=timezone.utc)))
        # Their uuids cost a read of some chunks: derive them when first asked for (a DataLoader
        # worker that only reads frames never pays).
        self._uuids_pending = (starts, np.asarray(zarr_ends, dtype=np.int64), first)
        self._ends = np.asarray(zarr_ends, dtype=np.int64).copy()

    @property
    def _metas(self) -> list[EpisodeMeta]:
        """The episode records, in order (uuids of adopted episodes derived on first use)."""
        if self._uuids_pending is not None:
            starts, ends, first = self._uuids_pending
            self._uuids_pending = None
            for meta, uid in zip(
                self._meta_list[first:], self._content_uuids(starts, ends, first), strict=True
            ):
                meta.uuid = uid
        return self._meta_list

    @_metas.setter
    def _metas(self, metas: list[EpisodeMeta]) -> None:
        self._meta_list = metas

    def _warn_short_arrays(self, n_frames: int) -> None:
        """Log arrays shorter than ``episode_ends[-1]`` (their missing rows raise when read)."""
        for arr in self._arrays.values():
            if arr.shape[0] < n_frames:
                logger.warning(
                    "%s/%s has %d rows but meta/episode_ends says %d: reading the missing rows fails",
                    self._zarr_dir,
                    arr.name,
                    arr.shape[0],
                    n_frames,
                )

    def _content_uuids(self, starts: np.ndarray, ends: np.ndarray, first: int) -> list[str]:
        """uuids for episodes ``first..`` of a store without our records, from what they hold.

        An episode's uuid hashes its length, every key's name, dtype and frame shape, every frame of the
        small (low-dimensional) keys (poses, qpos, actions, timestamps: cheap to read whole), and the
        first, middle and last frame of the large ones (images; an empty episode: the frame before it),
        plus how many earlier episodes of the store hashed the same (so identical episodes in one store
        stay apart). Not its position: a copy of the store (``cp -r``, another codec or chunking), a store
        holding some of the same episodes in another order, or the store with episodes appended gives
        the same episode the same uuid; episodes that differ in any low-dimensional value, or in those
        image frames, never share one. Cost: the small arrays once, plus about three image chunks per
        episode.
        """
        if first >= len(ends):
            return []
        rows_of: list[list[int]] = []
        for i in range(first, len(ends)):
            s, e = int(starts[i]), int(ends[i])
            rows_of.append(sorted({s, (s + e - 1) // 2, e - 1}) if e > s else ([s - 1] if s > 0 else []))
        wanted = np.unique(np.asarray([r for rows in rows_of for r in rows], dtype=np.int64))
        digests = [hashlib.sha256(f"{int(ends[i] - starts[i])}|".encode()) for i in range(first, len(ends))]
        for key in sorted(self._arrays):
            arr = self._arrays[key]
            head = f"{key}|{np.dtype(arr.dtype).str}|{tuple(arr.frame_shape)}|".encode()
            frame_bytes = int(np.prod(arr.frame_shape, dtype=np.int64)) * np.dtype(arr.dtype).itemsize
            whole = self._whole_rows(arr, int(ends[-1])) if frame_bytes <= FULL_HASH_FRAME_BYTES else None
            values = self._sample_rows(arr, wanted) if whole is None else {}
            for i, (digest, rows) in enumerate(zip(digests, rows_of, strict=True)):
                digest.update(head)
                if whole is not None:
                    digest.update(whole[int(starts[first + i]) : int(ends[first + i])].tobytes())
                    continue
                for r in rows:
                    digest.update(values.get(r, b"<missing>"))
        seen: dict[str, int] = {}
        uids = []
        for d in digests:
            h = d.hexdigest()
            seen[h] = seen.get(h, -1) + 1
            uids.append(uuid_lib.uuid5(FOREIGN_UUID_NAMESPACE, f"{h}:{seen[h]}").hex)
        return uids

    @staticmethod
    def _whole_rows(arr: ArrayHandle, n: int) -> np.ndarray | None:
        """Rows ``[0, n)`` of a small array, or None when it is short or a chunk does not decode (the
        uuid then samples rows like a large key's; verify names the damage)."""
        if arr.shape[0] < n:
            return None
        try:
            return arr.read_range(0, n)
        except Exception:  # numcodecs and zarr raise many types for a damaged chunk
            return None

    @staticmethod
    def _sample_rows(arr: ArrayHandle, rows: np.ndarray) -> dict[int, bytes]:
        """Bytes of the given rows that exist and decode (a damaged chunk only leaves its rows out)."""
        rows = rows[rows < arr.shape[0]]
        if not len(rows):
            return {}
        try:
            block = arr.read_rows(rows)
            return {int(r): block[j].tobytes() for j, r in enumerate(rows)}
        except Exception:  # a damaged chunk (numcodecs and zarr raise many types): go row by row
            out = {}
            for r in rows.tolist():
                with suppress(Exception):  # verify names the chunk; the uuid does not use it
                    out[r] = arr.read_rows(np.asarray([r]))[0].tobytes()
            return out

    @property
    def _writing_path(self) -> Path:
        return self._dataset_dir / WRITING_NAME

    # ------------------------------------------------------------------ properties
    @property
    def path(self) -> Path:
        """The dataset directory (holds ``replay_buffer.zarr``)."""
        return self._dataset_dir

    @property
    def zarr_path(self) -> Path:
        """The ``replay_buffer.zarr`` directory."""
        return self._zarr_dir

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def is_native(self) -> bool:
        """True if written by UniT Collect (has our metadata); False for plain replay buffers."""
        return self._native

    @property
    def n_episodes(self) -> int:
        """Committed episodes, including soft-deleted and rejected ones."""
        return len(self._meta_list)  # no uuid needed

    @property
    def n_frames(self) -> int:
        """Committed frames (``episode_ends[-1]``), including those of deleted episodes."""
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def episode_ends(self) -> np.ndarray:
        """``(n_episodes,)`` int64 cumulative exclusive ends of the committed episodes (a copy)."""
        return self._ends.copy()

    @property
    def keys(self) -> list[str]:
        """The per-frame keys (``data/*`` arrays), sorted."""
        return sorted(self._arrays)

    @property
    def raw_streams(self) -> list[str]:
        """Names of the raw streams (``raw/<stream>``), sorted."""
        return sorted(self._raw_arrays)

    @property
    def conventions(self) -> dict[str, Any] | None:
        """The conventions recorded at creation, or ``None`` for a store that does not record them."""
        return self._attrs.get("conventions")

    @property
    def image_codec(self) -> str:
        """The image codec new image arrays get (``"lossless"`` unless chosen at creation)."""
        return str(self._attrs.get("unit_collect", {}).get("image_codec", "lossless"))

    def spec(self, key: str) -> KeySpec:
        """Per-frame shape and dtype of ``key``."""
        arr = self._array(key)
        return KeySpec(tuple(arr.frame_shape), np.dtype(arr.dtype))

    def _array(self, key: str) -> ArrayHandle:
        try:
            return self._arrays[key]
        except KeyError:
            raise KeyError(
                f"no key {key!r} in {self._zarr_dir} (keys: {', '.join(self.keys) or 'none'})"
            ) from None

    def zarr_array(self, key: str) -> zarr.Array:
        """A fresh read-only zarr handle on ``data/<key>`` (its length may include uncommitted frames)."""
        self._array(key)
        return zarr.open_array(store=str(self._zarr_dir), path=f"data/{key}", mode="r", zarr_format=2)

    # ------------------------------------------------------------------ episodes
    def _index(self, episode: EpisodeId) -> int:
        """Episode index from an index (``0 <= i < n_episodes``; negative ones are refused, so a stray
        ``-1`` never edits the last episode) or a uuid."""
        if isinstance(episode, str):
            for i, m in enumerate(self._metas):
                if m.uuid == episode:
                    return i
            raise EpisodeNotFoundError(f"no episode with uuid {episode!r} in {self._zarr_dir}")
        if isinstance(episode, (bool, np.bool_)) or not isinstance(episode, (int, np.integer)):
            raise TypeError(f"episode must be an index or a uuid string, got {episode!r}")
        i = int(episode)
        if i < 0:
            raise EpisodeNotFoundError(
                f"episode {i}: negative indexes are refused; {self._zarr_dir} has "
                f"{count_noun(self.n_episodes, 'episode')}, indexed from 0"
            )
        if i >= self.n_episodes:
            raise EpisodeNotFoundError(
                f"episode {i} out of range: {self._zarr_dir} has {count_noun(self.n_episodes, 'episode')}"
            )
        return i

    def episode_meta(self, episode: EpisodeId) -> EpisodeMeta:
        """Metadata of one episode (a copy: change it with :meth:`relabel`)."""
        return self._metas[self._index(episode)].model_copy(deep=True)

    def episode_metas(self) -> list[EpisodeMeta]:
        """Metadata of every committed episode, in order (copies)."""
        return [m.model_copy(deep=True) for m in self._metas]

    def active_episodes(self) -> list[int]:
        """Indices of episodes to train on: not soft-deleted and status ``valid``."""
        return [i for i, m in enumerate(self._metas) if m.is_active]

    def episode_range(self, episode: EpisodeId) -> slice:
        """All stored frames of an episode (ignoring its trim) as a global slice."""
        i = self._index(episode)
        start = int(self._ends[i - 1]) if i > 0 else 0
        return slice(start, int(self._ends[i]))

    def episode_slice(self, episode: EpisodeId) -> slice:
        """The episode's frames after its trim, as a global slice (what readers should use)."""
        i = self._index(episode)
        full = self.episode_range(i)
        trim = self._meta_list[i].trim  # no uuid needed: frame reads stay free of the uuid derivation
        if trim is None:
            return full
        return slice(full.start + trim[0], full.start + min(trim[1], full.stop - full.start))

    def episode(self, episode: EpisodeId, keys: Iterable[str] | None = None) -> Episode:
        """Arrays (trimmed range) and metadata of one episode; ``keys`` limits which arrays are read."""
        i = self._index(episode)
        sl = self.episode_slice(i)
        wanted = list(keys) if keys is not None else self.keys
        data = {k: self.read_range(k, sl.start, sl.stop) for k in wanted}
        return Episode(index=i, meta=self.episode_meta(i), data=data)

    def raw(self, stream: str, episode: EpisodeId) -> dict[str, np.ndarray]:
        """All samples of raw ``stream`` recorded during an episode (empty arrays if none)."""
        if stream not in self._raw_arrays:
            raise KeyError(
                f"no raw stream {stream!r} in {self._zarr_dir} "
                f"(streams: {', '.join(self.raw_streams) or 'none'})"
            )
        i = self._index(episode)
        counts = [m.raw_samples.get(stream, 0) for m in self._metas[: i + 1]]
        stop = int(sum(counts))
        start = stop - counts[-1]
        arrays = self._raw_arrays[stream]
        short = [a for a in arrays.values() if a.shape[0] < stop and stop > start]
        if short:
            raise CorruptStoreError(
                f"{self._zarr_dir}/{short[0].name} has {short[0].shape[0]} samples but the episode "
                f"records say {self._raw_committed(stream)}: samples {short[0].shape[0]}.. are missing"
            )
        return {name: arr.read_range(start, stop) for name, arr in arrays.items()}

    # ------------------------------------------------------------------ fast reads
    def read_frames(
        self, key: str, indices: Sequence[int] | np.ndarray, *, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Rows of ``data/<key>`` at global frame ``indices``: ``(len(indices), *frame_shape)``.

        Decodes chunk files directly (each needed chunk once per call) instead of going through
        zarr's indexing: ~2.7x the rate per CPU-second for 1-frame image chunks, and free of zarr's
        per-call thread hop. ``out`` may be a preallocated array of that shape and dtype. Indices
        must lie in ``[0, n_frames)`` (committed frames; use :meth:`episode_slice` for an episode's).
        """
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= self.n_frames):
            raise IndexError(
                f"frame indices must lie in [0, {self.n_frames}) for {key!r}, got {idx.min()}..{idx.max()}"
            )
        arr = self._array(key)
        if len(idx):
            self._require_rows(arr, int(idx.max()) + 1)
        return arr.read_rows(idx, out=out)

    def read_range(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows ``[start, stop)`` of ``data/<key>`` (global frame indices, within the committed frames)."""
        if not 0 <= start <= stop <= self.n_frames:
            raise IndexError(
                f"range [{start}, {stop}) outside the {self.n_frames} committed frames of {key!r}"
            )
        arr = self._array(key)
        if stop > start:
            self._require_rows(arr, stop)
        return arr.read_range(start, stop)

    def _require_rows(self, arr: ArrayHandle, rows: int) -> None:
        """Refuse to read rows an array does not have (chunk padding would read as made-up values)."""
        if arr.shape[0] < rows:
            raise CorruptStoreError(
                f"{self._zarr_dir}/{arr.name} has {arr.shape[0]} rows but meta/episode_ends says "
                f"{self.n_frames}: frames {arr.shape[0]}..{self.n_frames - 1} are missing "
                "(run `unit-collect store verify`)"
            )

    # ------------------------------------------------------------------ attributes
    @property
    def attrs(self) -> dict[str, Any]:
        """The user attributes (a copy; change them with :meth:`set_attr` / :meth:`del_attr`)."""
        return json.loads(json.dumps({k: v for k, v in self._attrs.items() if k not in RESERVED_ATTRS}))

    def get_attr(self, key: str, default: Any = None) -> Any:
        """A user attribute from the root ``.zattrs`` (e.g. ``"split"``), or ``default``."""
        return self._attrs.get(key, default)

    def set_attr(self, key: str, value: Any) -> None:
        """Set a JSON-serialisable user attribute; the root ``.zattrs`` is replaced atomically."""
        self._require_writable()
        if key in RESERVED_ATTRS:
            raise ValueError(f"attribute {key!r} is managed by the store; use another name")
        try:
            json.dumps(value, allow_nan=False)  # NaN/Infinity are not JSON: strict parsers reject them
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"attribute {key!r} is not JSON-serialisable (finite numbers only): {exc}"
            ) from exc
        with self._editing():
            self._attrs[key] = value
            self._write_attrs(records=False)

    def del_attr(self, key: str) -> None:
        """Remove a user attribute (no error if absent)."""
        self._require_writable()
        if key in RESERVED_ATTRS:
            raise ValueError(f"attribute {key!r} is managed by the store")
        if key in self._attrs:
            with self._editing():
                self._attrs.pop(key)
                self._write_attrs(records=False)

    def _require_writable(self) -> None:
        if self._closed:
            raise StoreError(f"{self._zarr_dir} is closed")
        if self._mode != "a":
            raise ReadOnlyStoreError(
                f"{self._zarr_dir} was opened read-only; "
                f"use EpisodeStore.open({str(self._dataset_dir)!r}, mode='a') to change it"
            )

    def _write_attrs(self, *, records: bool = True) -> None:
        """The commit point: replace the root ``.zattrs`` (attributes + episode list) atomically.

        ``records=False`` writes the user attributes only: a foreign store stays foreign (no episode
        list, no ``unit_collect`` key), so e.g. saving a split into a UniT store adds just ``split``.
        """
        if records and not self._native:
            self._attrs["unit_collect"] = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "adopted": True}
            self._native = True
        if self._native:
            self._attrs["episodes"] = [m.to_json() for m in self._metas]
        try:
            write_file_atomic(
                self._zarr_dir / ".zattrs", json.dumps(self._attrs, indent=1).encode(), fsync=self._durable
            )
        except OSError as exc:
            raise write_error(exc, f"writing the episode records of {self._zarr_dir}") from exc

    def _write_zarr_ends(self) -> None:
        """Rewrite ``meta/episode_ends`` (and each raw stream's) from the committed records."""
        arr = self._root["meta/episode_ends"]
        if arr.shape[0] != len(self._ends) or (len(self._ends) and not np.array_equal(arr[:], self._ends)):
            arr.resize((len(self._ends),))
            if len(self._ends):
                arr[:] = self._ends
        for stream in self._raw_arrays:
            ends = np.cumsum([m.raw_samples.get(stream, 0) for m in self._metas]).astype(np.int64)
            rarr = self._root[f"raw/{stream}/meta/episode_ends"]
            if rarr.shape[0] != len(ends) or (len(ends) and not np.array_equal(rarr[:], ends)):
                rarr.resize((len(ends),))
                if len(ends):
                    rarr[:] = ends

    # ------------------------------------------------------------------ schema and low-level writes
    def _has_schema(self) -> bool:
        """True once committed frames fix the store's key set, shapes and dtypes, or (a plain replay
        buffer made by other code) its declared arrays do, even with 0 rows: they are kept, not dropped."""
        return bool(self._arrays) and (self.n_frames > 0 or not self._native)

    @property
    def required_keys(self) -> list[str] | None:
        """The key set every new frame must have (sorted), or ``None`` while any key set is accepted
        (one of our stores without frames). A recorder can check it before it starts."""
        return self.keys if self._has_schema() else None

    def _check_keys(self, keys: Iterable[str], where: str) -> None:
        """The key set of new frames must equal the store's (once the store has any frames)."""
        if not self._has_schema():
            return
        given, have = set(keys), set(self._arrays)
        unknown, missing = sorted(given - have), sorted(have - given)
        if unknown or missing:
            parts = [f"unknown key(s) {unknown}"] if unknown else []
            parts += [f"missing key(s) {missing}"] if missing else []
            declared = "" if self.n_frames else ", declared by this plain replay buffer's empty arrays"
            raise FrameError(f"{where}: {'; '.join(parts)} (store keys: {sorted(have)}{declared})")

    def _schema_for(self, sample: Mapping[str, Any], where: str) -> dict[str, KeySpec]:
        """Specs for a frame's keys: the store's, or new ones if the store has no frames yet."""
        if not sample:
            raise FrameError(f"{where}: a frame needs at least one key")
        self._check_keys(sample, where)
        if self._has_schema():
            return {k: self.spec(k) for k in sample}
        return {k: spec_for_new_key(k, np.asarray(v), where) for k, v in sample.items()}

    def _ensure_arrays(self, specs: Mapping[str, KeySpec]) -> None:
        """Create missing ``data/*`` arrays; on a store without frames, drop arrays not in ``specs``."""
        try:
            self._make_arrays(specs)
        except OSError as exc:
            raise write_error(exc, f"creating arrays in {self._zarr_dir}") from exc

    def _make_arrays(self, specs: Mapping[str, KeySpec]) -> None:
        self._truncate()  # rows left by a write whose rollback failed must not survive into this one
        data = self._root["data"]
        for key in list(self._arrays):
            if key not in specs or self.spec(key) != specs[key]:
                if self.n_frames > 0:
                    raise IncompatibleStoreError(f"key {key!r} differs from the store's arrays")
                del data[key]
                del self._arrays[key]
        for key, spec in specs.items():
            if key in self._arrays:
                continue
            chunk = codecs.chunk_frames(spec.shape, spec.dtype)
            quality = int(self._attrs.get("unit_collect", {}).get("jpeg_quality", 95))
            compressor = codecs.compressor_for(spec.shape, spec.dtype, self.image_codec, quality)
            created = data.create_array(
                key,
                shape=(0, *spec.shape),
                chunks=(chunk, *spec.shape),
                dtype=spec.dtype,
                compressors=compressor,
                fill_value=False if spec.dtype == np.bool_ else 0,
            )
            self._arrays[key] = open_handle(created, self._zarr_dir / "data" / key, f"data/{key}")

    def _write_rows(self, start: int, block: Mapping[str, np.ndarray], what: str) -> None:
        """Write a block of frames (all keys, same length) starting at global frame ``start``."""
        try:
            for key, rows in block.items():
                self._arrays[key].write_rows(start, rows)
        except OSError as exc:
            raise write_error(exc, what) from exc

    def _raw_specs(self, stream: str, sample: Mapping[str, Any], where: str) -> dict[str, KeySpec]:
        """Field specs of a raw stream: the existing stream's (checked against ``sample``) or new ones."""
        if not stream or "/" in stream or stream.startswith("."):
            raise FrameError(f"{where}: invalid raw stream name {stream!r}")
        if stream in self._raw_arrays:
            arrays = self._raw_arrays[stream]
            given, have = set(sample), set(arrays)
            if given != have:
                raise FrameError(
                    f"{where}: raw stream {stream!r} sample has fields {sorted(given)}, "
                    f"expected {sorted(have)}"
                )
            return {k: KeySpec(tuple(a.shape[1:]), np.dtype(a.dtype)) for k, a in arrays.items()}
        if not sample:
            raise FrameError(f"{where}: a raw sample needs at least one field")
        return {k: spec_for_new_key(f"{stream}/{k}", np.asarray(v), where) for k, v in sample.items()}

    def _ensure_raw(self, stream: str, specs: Mapping[str, KeySpec]) -> None:
        """Create a raw stream's arrays on first use (call inside a recorded write)."""
        if stream in self._raw_arrays:
            return
        try:
            self._make_raw(stream, specs)
        except OSError as exc:
            raise write_error(exc, f"creating raw stream {stream!r} in {self._zarr_dir}") from exc

    def _make_raw(self, stream: str, specs: Mapping[str, KeySpec]) -> None:
        # Build the stream's group under a temporary name and rename it into place, so a crash never
        # leaves a half-made stream (a directory rename is atomic).
        raw_dir = self._zarr_dir / "raw"
        tmp = raw_dir / f"{stream}.{uuid_lib.uuid4().hex[:12]}{PARTIAL_SUFFIX}"
        grp = zarr.open_group(str(tmp), mode="w-", zarr_format=2)
        grp.require_group("meta").create_array(
            "episode_ends", shape=(0,), chunks=(65536,), dtype="int64", compressors=None
        )
        data = grp.require_group("data")
        for k, spec in specs.items():
            data.create_array(
                k,
                shape=(0, *spec.shape),
                chunks=(codecs.chunk_frames(spec.shape, spec.dtype), *spec.shape),
                dtype=spec.dtype,
                compressors=codecs.lowdim_compressor(),
                fill_value=False if spec.dtype == np.bool_ else 0,
            )
        os.replace(tmp, raw_dir / stream)
        self._raw_arrays[stream] = self._open_raw(stream, self._root["raw"][stream])

    def _raw_committed(self, stream: str) -> int:
        return int(sum(m.raw_samples.get(stream, 0) for m in self._metas))

    def _write_raw_rows(self, stream: str, start: int, block: Mapping[str, np.ndarray], what: str) -> None:
        try:
            for name, rows in block.items():
                self._raw_arrays[stream][name].write_rows(start, rows)
        except OSError as exc:
            raise write_error(exc, what) from exc

    def _write_progress(self, record: Mapping[str, Any] | None) -> None:
        """Record (or clear) the write in flight, for recovery after a crash."""
        if record is None:
            self._writing_path.unlink(missing_ok=True)
            return
        try:
            write_file_atomic(self._writing_path, json.dumps(record).encode())
        except OSError as exc:
            raise write_error(exc, f"recording write progress in {self._writing_path}") from exc

    @contextmanager
    def _editing(self) -> Iterator[None]:
        """Mark an edit in flight so a crash during it gets its temporary files cleaned on the next
        open. The marker stays if the edit fails (the next open repairs); it is removed on success."""
        if self._writing_path.exists():  # inside a tracked write already (e.g. repair, a live episode)
            yield
            return
        self._write_progress({"kind": "edit", "pid": os.getpid()})
        yield
        self._write_progress(None)

    def _commit(self, meta: EpisodeMeta) -> int:
        """Append ``meta`` (with ``n_frames``/``raw_samples`` set) to the records: the commit point."""
        if self._durable:
            os.sync()  # the frames must reach the disk before the record that says they exist
        self._metas.append(meta)
        try:
            self._write_attrs()
        except StoreWriteError:
            self._metas.pop()
            raise
        self._ends = np.append(self._ends, self.n_frames + (meta.n_frames or 0)).astype(np.int64)
        try:
            self._write_zarr_ends()
        except OSError as exc:
            # Committed already (the records are the truth); the next open rewrites episode_ends.
            logger.warning(
                "episode committed but meta/episode_ends not rewritten (%s): next open repairs it", exc
            )
        return len(self._metas) - 1

    def _truncate(self) -> None:
        """Cut every array back to the committed length (drops frames of uncommitted writes)."""
        end = self.n_frames
        for arr in self._arrays.values():
            if arr.shape[0] < end:
                raise CorruptStoreError(
                    f"{self._zarr_dir}/{arr.name} has {arr.shape[0]} frames but the committed "
                    f"episodes need {end}: committed frames are missing (run `unit-collect store verify`)"
                )
            arr.resize(end)
        for stream, arrays in self._raw_arrays.items():
            rend = self._raw_committed(stream)
            for arr in arrays.values():
                if arr.shape[0] > rend:
                    arr.resize(rend)

    # ------------------------------------------------------------------ repair after a crash
    def _repair(self) -> None:
        """Restore ``len(data/*) == episode_ends[-1]`` after a crash; recover a live episode's frames."""
        record = None
        if self._writing_path.exists():
            try:
                record = json.loads(self._writing_path.read_text())
            except ValueError:
                record = {}
            removed = remove_partial_files(self._zarr_dir)
            removed += sum(
                1 for p in self._dataset_dir.glob(f"{WRITING_NAME}.*{PARTIAL_SUFFIX}") if _unlink(p)
            )
            if removed:
                logger.info("removed %d temporary files left by an interrupted write", removed)
        if record:
            self._recover(record)
        self._truncate()
        self._write_zarr_ends()
        if record is not None:
            self._write_progress(None)

    def _recover(self, record: Mapping[str, Any]) -> None:
        """Commit the flushed frames of a live episode whose writer died, marked ``recovered``."""
        frames = int(record.get("frames", 0))
        start = int(record.get("start", -1))
        kind = record.get("kind")
        if kind == "edit":
            return  # a metadata edit: its commit point is atomic, only temporary files were left
        if kind != "live" or frames <= 0 or start != self.n_frames:
            logger.warning("dropping an interrupted %s write in %s", kind or "unknown", self._zarr_dir)
            return
        short = [k for k, a in self._arrays.items() if a.shape[0] < start + frames]
        raw_counts = {s: int(v["samples"]) for s, v in record.get("raw", {}).items()}
        short += [
            f"raw/{s}/{k}"
            for s, n in raw_counts.items()
            for k, a in self._raw_arrays.get(s, {}).items()
            if a.shape[0] < self._raw_committed(s) + n
        ]
        missing_streams = [s for s, n in raw_counts.items() if n and s not in self._raw_arrays]
        if short or missing_streams or not self._arrays:
            logger.warning(
                "cannot recover the interrupted episode (incomplete arrays %s): dropping it", short
            )
            return
        try:
            meta = EpisodeMeta.model_validate(record["meta"])
        except (KeyError, ValueError):
            meta = EpisodeMeta()
        ts = None
        if cv.TIMESTAMP_KEY in self._arrays:
            ts = np.asarray(
                self._arrays[cv.TIMESTAMP_KEY].read_range(start, start + frames), dtype=np.float64
            )
        duration, rate = _measured_timing(ts)
        meta = meta.model_copy(
            update={
                "recovered": True,
                "n_frames": frames,
                "raw_samples": {s: n for s, n in raw_counts.items() if n},
                "duration_s": duration if duration is not None else meta.duration_s,
                "rate_hz": rate if rate is not None else meta.rate_hz,
            }
        )
        self._commit(EpisodeMeta.model_validate(meta.model_dump()))
        logger.warning(
            "recovered %d frames of interrupted episode %s in %s", frames, meta.uuid, self._zarr_dir
        )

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
        self._require_writable()
        self._require_no_writer()
        meta = _as_meta(meta)
        self._check_new_uuid(meta.uuid)
        where = f"episode {meta.uuid} for {self._zarr_dir}"
        if not arrays:
            raise FrameError(f"{where}: no arrays given")
        blocks = {k: np.asarray(v) for k, v in arrays.items()}
        lengths = {k: (v.shape[0] if v.ndim else -1) for k, v in blocks.items()}
        n = next(iter(lengths.values()))
        if n < 1 or any(v != n for v in lengths.values()):
            raise FrameError(f"{where}: every array needs the same number of frames >= 1, got {lengths}")
        specs = self._schema_for({k: v[0] for k, v in blocks.items()}, where)
        block = {k: coerce_block(k, blocks[k], specs[k], where) for k in specs}
        raw_blocks = {s: {f: np.asarray(v) for f, v in fields.items()} for s, fields in (raw or {}).items()}
        raw_specs = {}
        for stream, fields in raw_blocks.items():
            counts = {f: (v.shape[0] if v.ndim else -1) for f, v in fields.items()}
            if len(set(counts.values())) != 1 or min(counts.values()) < 0:
                raise FrameError(f"{where}: raw stream {stream!r} fields need the same length, got {counts}")
            if next(iter(counts.values())) > 0:
                sample = {f: v[0] for f, v in fields.items()}
                raw_specs[stream] = self._raw_specs(stream, sample, where)
        raw_rows = {
            s: {f: coerce_block(f"{s}/{f}", raw_blocks[s][f], spec[f], where) for f in spec}
            for s, spec in raw_specs.items()
        }
        start = self.n_frames
        self._write_progress({"kind": "bulk", "uuid": meta.uuid, "start": start, "pid": os.getpid()})
        try:
            self._ensure_arrays(specs)
            self._write_rows(start, block, f"writing episode {meta.uuid} to {self._zarr_dir}")
            raw_counts = {}
            for stream, rblock in raw_rows.items():
                self._ensure_raw(stream, raw_specs[stream])
                self._write_raw_rows(stream, self._raw_committed(stream), rblock, f"writing raw {stream!r}")
                raw_counts[stream] = len(next(iter(rblock.values())))
            ts = block.get(cv.TIMESTAMP_KEY)
            duration, rate = _measured_timing(ts)
            meta = _with_counts(meta, n, raw_counts, duration, rate)
            index = self._commit(meta)
        except BaseException as exc:
            self._rollback_uncommitted()
            if isinstance(exc, StoreWriteError):
                raise type(exc)(
                    exc.errno,
                    f"{exc.strerror}; nothing of this episode was committed, "
                    f"committed episodes intact: {self.n_episodes}",
                ) from exc
            raise
        self._write_progress(None)
        return index

    def begin_episode(
        self, meta: EpisodeMeta | Mapping[str, Any] | None = None, *, flush_frames: int = 8
    ) -> Any:
        """Start a live episode; returns an :class:`~unit_collect.core.store.writer.EpisodeWriter`.

        Use it as ``with store.begin_episode(meta) as ep: ep.append(frame)``: a clean exit commits,
        an exception aborts. Frames reach the disk every ``flush_frames`` frames; a crash loses at most
        the frames since the last flush (the rest are recovered on the next open).
        """
        return self._begin(meta, flush_frames=flush_frames, recoverable=True)

    def _begin(
        self, meta: EpisodeMeta | Mapping[str, Any] | None, *, flush_frames: int, recoverable: bool
    ) -> Any:
        """A writer; ``recoverable=False`` (copies, e.g. merge) drops a partial episode after a crash."""
        from unit_collect.core.store.writer import EpisodeWriter  # the writer builds on this class

        self._require_writable()
        self._require_no_writer()
        meta = _as_meta(meta)
        self._check_new_uuid(meta.uuid)
        self._writer = EpisodeWriter(self, meta, flush_frames=flush_frames, recoverable=recoverable)
        return self._writer

    def _require_no_writer(self) -> None:
        if self._writer is not None and not self._writer.finished:
            raise StoreError(
                f"episode {self._writer.meta.uuid} is still being written to {self._zarr_dir}: "
                "commit() or abort() it first"
            )

    def _check_new_uuid(self, uid: str) -> None:
        if any(m.uuid == uid for m in self._metas):
            raise FrameError(f"an episode with uuid {uid!r} is already in {self._zarr_dir}")

    def _rollback_uncommitted(self) -> None:
        """Best effort: cut arrays back to the committed length and clear the progress record."""
        try:
            self._truncate()
            self._write_progress(None)
        except Exception as exc:  # e.g. still no disk space: the next open(mode="a") repairs
            logger.warning(
                "could not roll back the uncommitted write in %s (%s); next open repairs it",
                self._zarr_dir,
                exc,
            )

    def discard_last(self) -> EpisodeMeta:
        """Remove the last committed episode for good (e.g. to re-record it); returns its metadata."""
        self._require_writable()
        self._require_no_writer()
        if not self._metas:
            raise EpisodeNotFoundError(f"{self._zarr_dir} has no episodes to discard")
        with self._editing():
            meta = self._metas.pop()
            try:
                self._write_attrs()
            except StoreWriteError:
                self._metas.append(meta)
                raise
            self._ends = self._ends[:-1]
            self._write_zarr_ends()
            self._truncate()
        logger.info("discarded episode %s (%s frames)", meta.uuid, meta.n_frames)
        return meta

    # ------------------------------------------------------------------ editing metadata
    def _update_metas(self, updates: Mapping[int, Mapping[str, Any]]) -> None:
        """Apply validated field updates to episodes and commit them in one attribute write."""
        self._require_writable()
        old = list(self._metas)
        new = list(self._metas)
        for i, changes in updates.items():
            merged = {**old[i].model_dump(), **changes}
            new[i] = EpisodeMeta.model_validate(merged)
        self._metas = new
        try:
            with self._editing():
                self._write_attrs()
        except StoreWriteError:
            self._metas = old
            raise

    def delete(self, episodes: EpisodeId | Iterable[EpisodeId]) -> None:
        """Soft-delete episodes: hidden from :meth:`active_episodes`, data kept until :meth:`compact`."""
        self._update_metas({i: {"deleted": True} for i in self._indices(episodes)})

    def undelete(self, episodes: EpisodeId | Iterable[EpisodeId]) -> None:
        """Reverse :meth:`delete` (possible until :meth:`compact`)."""
        self._update_metas({i: {"deleted": False} for i in self._indices(episodes)})

    def _indices(self, episodes: EpisodeId | Iterable[EpisodeId]) -> list[int]:
        if isinstance(episodes, (str, int, np.integer)):
            episodes = [episodes]
        return [self._index(e) for e in episodes]

    def trim(self, episode: EpisodeId, start: int, stop: int | None = None) -> None:
        """Keep frames ``[start, stop)`` of an episode (relative to its stored frames, untrimmed).

        Non-destructive until :meth:`compact`; ``trim(i, 0, None)`` restores the full episode.
        """
        i = self._index(episode)
        n = self._metas[i].n_frames or 0
        stop = n if stop is None else int(stop)
        if not 0 <= int(start) < stop <= n:
            raise ValueError(f"trim({start}, {stop}) of episode {i}: need 0 <= start < stop <= {n}")
        self._update_metas({i: {"trim": None if (start, stop) == (0, n) else (int(start), stop)}})

    def relabel(self, episode: EpisodeId, **fields: Any) -> EpisodeMeta:
        """Change metadata fields of an episode (e.g. ``status="rejected"``, ``object="ball"``)."""
        bad = sorted(set(fields) & STORE_MANAGED_FIELDS)
        if bad:
            raise ValueError(
                f"{bad} are managed by the store (use delete/undelete/trim); cannot relabel them"
            )
        unknown = sorted(set(fields) - set(EpisodeMeta.model_fields))
        if unknown:
            raise ValueError(f"unknown metadata field(s) {unknown}; put free-form values in extra={{...}}")
        i = self._index(episode)
        self._update_metas({i: fields})
        return self.episode_meta(i)

    # ------------------------------------------------------------------ compact, merge, verify
    def compact(self, *, drop_rejected: bool = False) -> int:
        """Rewrite the store without soft-deleted episodes (and rejected ones if asked), with trims
        applied; returns how many episodes were removed. Attributes (e.g. a saved split) are kept.

        The new copy is built beside the old one and swapped in with two renames; a crash in between
        is undone on the next open.
        """
        from unit_collect.core.store.maintenance import compact_store

        self._require_writable()
        self._require_no_writer()
        removed = compact_store(self, drop_rejected=drop_rejected)
        self._load()
        return removed

    def check_complete(self) -> None:
        """Raise :class:`CorruptStoreError` naming every array (data and raw) that holds fewer rows
        than the committed episodes claim; cheap (reads no chunk), works on read-only stores."""
        short = [
            f"{arr.name} has {arr.shape[0]} rows, meta/episode_ends says {self.n_frames}"
            for arr in (self._arrays[k] for k in self.keys)
            if arr.shape[0] < self.n_frames
        ]
        for stream in self.raw_streams:
            need = self._raw_committed(stream)
            short += [
                f"{arr.name} has {arr.shape[0]} samples, the episode records say {need}"
                for arr in self._raw_arrays[stream].values()
                if arr.shape[0] < need
            ]
        if short:
            raise CorruptStoreError(f"{self._zarr_dir} is missing committed frames: {'; '.join(short)}")

    def check_mergeable(self, other: EpisodeStore) -> None:
        """Raise :class:`IncompatibleStoreError` (or :class:`StoreError` for the store itself) unless
        ``merge(other)`` can append ``other``'s episodes; writes nothing, works on read-only stores.

        Run it over every source first (and over the sources against each other when this store is
        still empty) so a merge of several stores either starts or changes nothing.
        """
        from unit_collect.core.store.maintenance import check_mergeable

        check_mergeable(self, other)

    def merge(self, other: EpisodeStore | str | os.PathLike) -> Any:
        """Append ``other``'s episodes (not soft-deleted, uuid not already here, trims applied) with
        their metadata and raw streams; returns a
        :class:`~unit_collect.core.store.maintenance.MergeReport`."""
        from unit_collect.core.store.maintenance import merge_store

        self._require_writable()
        self._require_no_writer()
        return merge_store(self, other)

    def verify(self, *, decode: bool = True) -> Any:
        """Check the store's consistency (and decode every committed chunk unless ``decode=False``);
        returns a :class:`~unit_collect.core.store.maintenance.VerifyReport` that names each problem."""
        from unit_collect.core.store.maintenance import verify_store

        return verify_store(self, decode=decode)

    def info(self) -> Any:
        """A summary (:class:`~unit_collect.core.store.maintenance.StoreInfo`) for
        ``unit-collect store info``."""
        from unit_collect.core.store.maintenance import store_info

        return store_info(self)


def _unlink(path: Path) -> bool:
    path.unlink(missing_ok=True)
    return True


def _as_meta(meta: EpisodeMeta | Mapping[str, Any] | None) -> EpisodeMeta:
    if meta is None:
        return EpisodeMeta()
    if isinstance(meta, EpisodeMeta):
        return meta.model_copy(deep=True)
    return EpisodeMeta.model_validate(dict(meta))


def _with_counts(
    meta: EpisodeMeta,
    n_frames: int,
    raw_counts: Mapping[str, int],
    duration: float | None,
    rate: float | None,
) -> EpisodeMeta:
    """``meta`` with the store-measured fields filled in (validated again, e.g. the trim range)."""
    data = meta.model_dump()
    data.update(n_frames=n_frames, raw_samples={s: n for s, n in raw_counts.items() if n})
    if duration is not None:
        data["duration_s"] = duration
    if rate is not None:
        data["rate_hz"] = rate
    return EpisodeMeta.model_validate(data)


def _restore_if_interrupted_compact(dataset: Path, zdir: Path) -> None:
    """Finish or undo a compact() that a crash interrupted between its renames."""
    old = dataset / (ZARR_NAME + ".old")
    new = dataset / (ZARR_NAME + ".compacting")
    if not zdir.exists() and old.is_dir():
        os.replace(old, zdir)
        logger.warning("restored %s from the backup of an interrupted compact", zdir)
    if old.is_dir():
        shutil.rmtree(old)
    if new.is_dir():
        shutil.rmtree(new)
