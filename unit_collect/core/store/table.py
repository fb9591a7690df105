"""The array table: everything a store holds, as the writer, recovery, edits and maintenance see it.

One :class:`ArrayTable` per open store owns the root attributes and episode records, the committed
episode ends, the ``data/*`` arrays, the raw streams and ``meta/episode_ends`` handles, the schema
checks, the staged row writes and the publish step (docs/data-format.md, "Commit protocol"):

- rows of a write in flight are written past each array's published length (invisible to every zarr
  reader: they read ``shape[0]`` rows), including the chunks of arrays that do not exist yet;
- :meth:`ArrayTable.publish` makes new records, lengths and episode ends visible in one atomic step
  (:mod:`unit_collect.core.store.publish`); that is the commit point for us and for peers alike;
- :meth:`ArrayTable.rollback` deletes every staged chunk file, so a failed write leaves nothing behind.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from unit_collect.core.store import adopt, codecs
from unit_collect.core.store.chunks import (
    ArrayHandle,
    ChunkArray,
    ZarrArray,
    array_meta,
    open_handle,
    write_error,
    write_file_atomic,
)
from unit_collect.core.store.errors import (
    CorruptStoreError,
    FrameError,
    IncompatibleStoreError,
    ReadOnlyStoreError,
    StoreError,
    StoreWriteError,
)
from unit_collect.core.store.layout import (
    EPISODE_ENDS_CHUNK,
    FORMAT_NAME,
    FORMAT_VERSION,
    WRITING_NAME,
    Mode,
    write_groups,
)
from unit_collect.core.store.meta import EpisodeMeta
from unit_collect.core.store.publish import ZATTRS, Publisher
from unit_collect.core.store.reads import TableReads
from unit_collect.core.store.schema import KeySpec, spec_for_new_key

logger = logging.getLogger(__name__)

ENDS = "meta/episode_ends"
LOAD_TRIES = 5


def ends_meta(chunk: int = EPISODE_ENDS_CHUNK) -> dict[str, Any]:
    """The ``.zarray`` of an empty ``episode_ends`` (int64, uncompressed like diffusion_policy's)."""
    return array_meta((0,), (chunk,), np.dtype(np.int64), None)


class ArrayTable(TableReads):
    """The arrays, records and episode ends of one store, and the only code that writes them."""

    def __init__(self, dataset_dir: Path, zarr_dir: Path, mode: Mode, *, durable: bool = True):
        self.dataset_dir = dataset_dir
        self.zarr_dir = zarr_dir
        self.mode: Mode = mode
        self.durable = durable
        self.publisher = Publisher(zarr_dir, durable=durable)
        self.writer: Any = None  # the live EpisodeWriter, if any
        self.closed = False
        self.attrs: dict[str, Any] = {}
        self.native = False
        self.arrays: dict[str, ArrayHandle] = {}
        self.raw_arrays: dict[str, dict[str, ArrayHandle]] = {}
        self.ends = np.zeros(0, dtype=np.int64)
        self.zarr_ends = np.zeros(0, dtype=np.int64)
        self._ends_arrays: dict[str, ArrayHandle] = {}  # "" for meta/episode_ends, else the raw stream
        self._meta_list: list[EpisodeMeta] = []
        # (starts, ends, first) while the uuids of episodes known only from episode_ends are not derived
        self._uuids_pending: tuple[np.ndarray, np.ndarray, int] | None = None
        self._pending: dict[str, dict[str, Any]] = {}  # arrays made for a write, not published yet
        self._withdrawn: set[str] = set()  # array folders to delete once a publish leaves them out
        self.dirty = False  # a rollback failed: staged chunks may be left (dropped before the next write)

    # ------------------------------------------------------------------ loading
    @property
    def writing_path(self) -> Path:
        return self.dataset_dir / WRITING_NAME

    @property
    def strict(self) -> bool:
        """Missing chunk files are errors (our stores write every chunk; others may skip fill chunks)."""
        return self.native and not self.attrs.get("unit_collect", {}).get("adopted", False)

    def load(self) -> None:
        """Read records, episode ends and array handles from one published generation."""
        for attempt in range(LOAD_TRIES):
            head = self.publisher.head
            try:
                self._load(head)
                return
            except FileNotFoundError:  # a writer published (and removed that generation) meanwhile
                if attempt == LOAD_TRIES - 1:
                    raise

    def _read_json(self, rel: str, head: Path | None) -> Any:
        """A published JSON file as of generation ``head`` (``None`` if absent or a link that does not
        resolve yet: an array whose first rows are not committed)."""
        path = self.publisher.published_path(rel, head)
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            if head is not None and path != self.zarr_dir / rel and not head.is_dir():
                raise  # that generation was replaced meanwhile: load again
            return None
        except ValueError as exc:
            raise CorruptStoreError(f"{self.zarr_dir / rel} is not valid JSON: {exc}") from exc

    def _load(self, head: Path | None) -> None:
        self.attrs = self._read_json(ZATTRS, head) or {}
        self.native = isinstance(self.attrs.get("unit_collect"), dict)
        self._uuids_pending = None
        self._pending, self._withdrawn = {}, set()
        self.arrays = self._open_group("data", head)
        ends_meta_doc = self._read_json(f"{ENDS}/.zarray", head)
        self._ends_arrays = {"": self._handle(ENDS, ends_meta_doc)}
        self.zarr_ends = np.asarray(self._ends_arrays[""].read_range(0, int(ends_meta_doc["shape"][0])))
        self.zarr_ends = self.zarr_ends.astype(np.int64)
        if self.native:
            try:
                metas = [EpisodeMeta.model_validate(d) for d in self.attrs.get("episodes", [])]
            except ValueError as exc:
                raise CorruptStoreError(
                    f"episode metadata in {self.zarr_dir}/.zattrs is invalid: {exc}"
                ) from exc
            self._meta_list = metas
            self.ends = np.cumsum(np.asarray([m.n_frames or 0 for m in metas], dtype=np.int64))
            # Episodes appended by other replay-buffer code (e.g. diffusion_policy's ReplayBuffer)
            # extend episode_ends past our records: adopt them rather than lose them.
            n = len(self.ends)
            zends = self.zarr_ends
            if len(zends) > n and np.array_equal(zends[:n], self.ends) and not self.writing_path.exists():
                self._adopt_foreign(zends, first=n)
        else:
            self._meta_list = []
            self.ends = np.zeros(0, dtype=np.int64)
            self._adopt_foreign(self.zarr_ends, first=0)
        self.raw_arrays = {}
        raw_dir = self.zarr_dir / "raw"
        for stream in sorted(os.listdir(raw_dir)) if raw_dir.is_dir() else []:
            base = f"raw/{stream}"
            if not (self.zarr_dir / base / ".zgroup").exists():
                continue
            rmeta = self._read_json(f"{base}/{ENDS}/.zarray", head)
            if rmeta is None:
                continue  # a stream whose first episode is not committed: not published yet
            if not (self.zarr_dir / base / "data").is_dir():
                raise CorruptStoreError(f"{self.zarr_dir}/{base} lacks data/ or meta/episode_ends")
            self.raw_arrays[stream] = self._open_group(f"{base}/data", head)
            self._ends_arrays[stream] = self._handle(f"{base}/{ENDS}", rmeta)

    def _handle(self, rel: str, meta: dict[str, Any]) -> ArrayHandle:
        return open_handle(self.zarr_dir / rel, rel, meta, strict=self.strict)

    def _open_group(self, rel: str, head: Path | None) -> dict[str, ArrayHandle]:
        """Handles of the published arrays of group ``rel`` (folders without a ``.zarray`` are skipped)."""
        base = self.zarr_dir / rel
        out: dict[str, ArrayHandle] = {}
        for name in sorted(os.listdir(base)) if base.is_dir() else []:
            if not (base / name).is_dir() or (base / name / ".zgroup").exists():
                continue
            meta = self._read_json(f"{rel}/{name}/.zarray", head)
            if meta is not None:
                out[name] = self._handle(f"{rel}/{name}", meta)
        return out

    def _adopt_foreign(self, zarr_ends: np.ndarray, first: int) -> None:
        """Synthesise records for episodes known only from ``meta/episode_ends``."""
        adopt.check_ends(zarr_ends, f"{self.zarr_dir}/{ENDS}")
        adopt.warn_short_arrays(self.arrays, int(zarr_ends[-1]) if len(zarr_ends) else 0, self.zarr_dir)
        self._meta_list.extend(adopt.foreign_metas(zarr_ends, first))
        # Their uuids cost a read of some chunks: derive them when first asked for (a DataLoader
        # worker that only reads frames never pays).
        starts = np.concatenate([[0], zarr_ends[:-1]]).astype(np.int64)
        self._uuids_pending = (starts, np.asarray(zarr_ends, dtype=np.int64), first)
        self.ends = np.asarray(zarr_ends, dtype=np.int64).copy()

    # ------------------------------------------------------------------ records
    @property
    def metas(self) -> list[EpisodeMeta]:
        """The episode records, in order (uuids of adopted episodes derived on first use)."""
        if self._uuids_pending is not None:
            starts, ends, first = self._uuids_pending
            self._uuids_pending = None
            uids = adopt.content_uuids(self.arrays, starts, ends, first)
            for meta, uid in zip(self._meta_list[first:], uids, strict=True):
                meta.uuid = uid
        return self._meta_list

    @property
    def meta_list(self) -> list[EpisodeMeta]:
        """The records without deriving pending uuids (for frame reads, which never need them)."""
        return self._meta_list

    def spec(self, key: str) -> KeySpec:
        arr = self.array(key)
        return KeySpec(tuple(arr.frame_shape), np.dtype(arr.dtype))

    def raw_stream_specs(self, stream: str) -> dict[str, KeySpec]:
        return {k: KeySpec(tuple(a.shape[1:]), np.dtype(a.dtype)) for k, a in self.raw_arrays[stream].items()}

    def ends_array(self, stream: str = "") -> ArrayHandle:
        """The handle of ``meta/episode_ends`` (or of raw ``stream``'s)."""
        return self._ends_arrays[stream]

    # ------------------------------------------------------------------ state checks
    def require_writable(self) -> None:
        if self.closed:
            raise StoreError(f"{self.zarr_dir} is closed")
        if self.mode != "a":
            raise ReadOnlyStoreError(
                f"{self.zarr_dir} was opened read-only; "
                f"use EpisodeStore.open({str(self.dataset_dir)!r}, mode='a') to change it"
            )

    def require_no_writer(self) -> None:
        if self.writer is not None and not self.writer.finished:
            raise StoreError(
                f"episode {self.writer.meta.uuid} is still being written to {self.zarr_dir}: "
                "commit() or abort() it first"
            )

    def check_new_uuid(self, uid: str) -> None:
        if any(m.uuid == uid for m in self.metas):
            raise FrameError(f"an episode with uuid {uid!r} is already in {self.zarr_dir}")

    # ------------------------------------------------------------------ schema
    def has_schema(self) -> bool:
        """True once committed frames fix the store's key set, shapes and dtypes, or (a plain replay
        buffer made by other code) its declared arrays do, even with 0 rows: they are kept, not dropped."""
        return bool(self.arrays) and (self.n_frames > 0 or not self.native)

    def check_keys(self, keys: Iterable[str], where: str) -> None:
        """The key set of new frames must equal the store's (once the store has any frames)."""
        if not self.has_schema():
            return
        given, have = set(keys), set(self.arrays)
        unknown, missing = sorted(given - have), sorted(have - given)
        if unknown or missing:
            parts = [f"unknown key(s) {unknown}"] if unknown else []
            parts += [f"missing key(s) {missing}"] if missing else []
            declared = "" if self.n_frames else ", declared by this plain replay buffer's empty arrays"
            raise FrameError(f"{where}: {'; '.join(parts)} (store keys: {sorted(have)}{declared})")

    def schema_for(self, sample: Mapping[str, Any], where: str) -> dict[str, KeySpec]:
        """Specs for a frame's keys: the store's, or new ones if the store has no frames yet."""
        if not sample:
            raise FrameError(f"{where}: a frame needs at least one key")
        self.check_keys(sample, where)
        if self.has_schema():
            return {k: self.spec(k) for k in sample}
        return {k: spec_for_new_key(k, np.asarray(v), where) for k, v in sample.items()}

    def raw_specs(self, stream: str, sample: Mapping[str, Any], where: str) -> dict[str, KeySpec]:
        """Field specs of a raw stream: the existing stream's (checked against ``sample``) or new ones."""
        if not stream or "/" in stream or stream.startswith("."):
            raise FrameError(f"{where}: invalid raw stream name {stream!r}")
        if stream in self.raw_arrays:
            have = self.raw_stream_specs(stream)
            if set(sample) != set(have):
                raise FrameError(
                    f"{where}: raw stream {stream!r} sample has fields {sorted(sample)}, "
                    f"expected {sorted(have)}"
                )
            return have
        if not sample:
            raise FrameError(f"{where}: a raw sample needs at least one field")
        return {k: spec_for_new_key(f"{stream}/{k}", np.asarray(v), where) for k, v in sample.items()}

    def _new_array(self, rel: str, spec: KeySpec, compressor: Any) -> ArrayHandle:
        """An array folder for a write in flight: its chunks are staged, its ``.zarray`` is published
        with the commit (a link that resolves only then)."""
        chunk = codecs.chunk_frames(spec.shape, spec.dtype)
        meta = array_meta((0, *spec.shape), (chunk, *spec.shape), spec.dtype, compressor, fill_value=0)
        return self._pending_array(rel, meta)

    def _pending_array(self, rel: str, meta: dict[str, Any], *, fresh: bool = True) -> ChunkArray:
        path = self.zarr_dir / rel
        if fresh and rel not in self._withdrawn:
            shutil.rmtree(path, ignore_errors=True)  # leftovers of an earlier failed write
        self._withdrawn.discard(rel)
        path.mkdir(parents=True, exist_ok=True)
        self._pending[rel] = meta
        return ChunkArray(path, rel, meta, strict=True)

    def add_array_like(self, rel: str, src: ArrayHandle) -> ChunkArray:
        """A new array at ``rel`` with ``src``'s dtype, codecs and time chunks (compact's copies)."""
        meta = {**src.meta, "shape": [0, *src.meta["shape"][1:]]}
        if ChunkArray.open(self.zarr_dir, rel, meta) is None:  # chunked across frames: time chunks only
            meta = {**meta, "chunks": [src.chunks[0], *meta["shape"][1:]], "order": "C"}
        parts = rel.split("/")
        if parts[0] == "raw":
            write_groups(
                self.zarr_dir, "raw", "/".join(parts[:2]), "/".join(parts[:3]), f"{'/'.join(parts[:2])}/meta"
            )
            if parts[1] not in self._ends_arrays:
                self._ends_arrays[parts[1]] = self._pending_array(f"raw/{parts[1]}/{ENDS}", ends_meta())
        handle = self._pending_array(rel, meta)
        self._register(rel, handle)
        return handle

    @property
    def pending_arrays(self) -> dict[str, dict[str, Any]]:
        """The ``.zarray`` of each array made for the write in flight (recorded for crash recovery)."""
        return {rel: dict(meta) for rel, meta in self._pending.items()}

    def restore_pending(self, pending: Mapping[str, Mapping[str, Any]]) -> None:
        """Re-open the arrays an interrupted write had made (from its progress record), for recovery."""
        for rel, meta in pending.items():
            if (self.zarr_dir / rel).is_dir():
                self._register(rel, self._pending_array(rel, dict(meta), fresh=False))

    def _register(self, rel: str, handle: ArrayHandle) -> None:
        """File a new array's handle under its place: ``data/<key>``, a raw field or a raw episode_ends."""
        parts = rel.split("/")
        if parts[0] == "data":
            self.arrays[parts[1]] = handle
        elif parts[-2:] == ["meta", "episode_ends"]:
            self._ends_arrays[parts[1]] = handle
        else:
            self.raw_arrays.setdefault(parts[1], {})[parts[-1]] = handle

    def ensure_arrays(self, specs: Mapping[str, KeySpec]) -> None:
        """Make ``data/*`` arrays for ``specs``; on a store without frames, arrays not in ``specs`` (or
        with other specs) are replaced at the next publish."""
        try:
            for key in list(self.arrays):
                if key not in specs or self.spec(key) != specs[key]:
                    if self.n_frames > 0:
                        raise IncompatibleStoreError(f"key {key!r} differs from the store's arrays")
                    del self.arrays[key]
                    self._withdrawn.add(f"data/{key}")
            quality = int(self.attrs.get("unit_collect", {}).get("jpeg_quality", 95))
            for key, spec in specs.items():
                if key not in self.arrays:
                    compressor = codecs.compressor_for(spec.shape, spec.dtype, self.image_codec, quality)
                    self.arrays[key] = self._new_array(f"data/{key}", spec, compressor)
        except OSError as exc:
            raise write_error(exc, f"creating arrays in {self.zarr_dir}") from exc

    def ensure_raw(self, stream: str, specs: Mapping[str, KeySpec]) -> None:
        """Make a raw stream's arrays on first use (published with the next commit)."""
        if stream in self.raw_arrays:
            return
        base = f"raw/{stream}"
        try:
            write_groups(self.zarr_dir, "raw", base, f"{base}/data", f"{base}/meta")
            self.raw_arrays[stream] = {
                k: self._new_array(f"{base}/data/{k}", spec, codecs.lowdim_compressor())
                for k, spec in specs.items()
            }
            self._ends_arrays[stream] = self._pending_array(f"{base}/{ENDS}", ends_meta())
        except OSError as exc:
            raise write_error(exc, f"creating raw stream {stream!r} in {self.zarr_dir}") from exc

    @property
    def image_codec(self) -> str:
        return str(self.attrs.get("unit_collect", {}).get("image_codec", "lossless"))

    # ------------------------------------------------------------------ staged writes
    def write_rows(self, start: int, block: Mapping[str, np.ndarray], what: str) -> None:
        """Stage a block of frames (all keys, same length) at global frame ``start``."""
        try:
            for key, rows in block.items():
                self.arrays[key].write_rows(start, rows)
        except OSError as exc:
            raise write_error(exc, what) from exc

    def write_raw_rows(self, stream: str, start: int, block: Mapping[str, np.ndarray], what: str) -> None:
        try:
            for name, rows in block.items():
                self.raw_arrays[stream][name].write_rows(start, rows)
        except OSError as exc:
            raise write_error(exc, what) from exc

    def write_progress(self, record: Mapping[str, Any] | None) -> None:
        """Record (or clear) the write in flight, for recovery after a crash."""
        if record is None:
            self.writing_path.unlink(missing_ok=True)
            return
        try:
            write_file_atomic(self.writing_path, json.dumps(record).encode())
        except OSError as exc:
            raise write_error(exc, f"recording write progress in {self.writing_path}") from exc

    @contextmanager
    def editing(self) -> Iterator[None]:
        """Mark an edit in flight so a crash during it gets its temporary files cleaned on the next
        open. The marker stays if the edit fails (the next open repairs); it is removed on success."""
        if self.writing_path.exists():  # inside a tracked write already (e.g. repair, a live episode)
            yield
            return
        self.write_progress({"kind": "edit", "pid": os.getpid()})
        yield
        self.write_progress(None)

    # ------------------------------------------------------------------ publishing
    def publish(
        self,
        metas: list[EpisodeMeta] | None = None,
        *,
        records: bool = True,
        what: str = "",
    ) -> None:
        """Make ``metas`` (default: the current records) the committed episodes, with every array's
        length and every episode_ends following them, in one atomic step; nothing changes on error.

        ``records=False`` changes the user attributes only: a plain replay buffer stays plain."""
        metas = self.metas if metas is None else metas
        attrs = dict(self.attrs)
        native = self.native
        if records and not native:
            attrs["unit_collect"] = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "adopted": True}
            native = True
        if native:
            attrs["episodes"] = [m.to_json() for m in metas]
            ends = np.cumsum(np.asarray([m.n_frames or 0 for m in metas], dtype=np.int64))
        else:
            ends = self.ends
        files: dict[str, bytes] = {ZATTRS: json.dumps(attrs, indent=1).encode()}
        try:
            if records or self.publisher.is_linked():
                n = int(ends[-1]) if len(ends) else 0
                files[f"{ENDS}/.zarray"] = self._write_ends("", ends)
                for key, arr in self.arrays.items():
                    files[f"data/{key}/.zarray"] = arr.meta_bytes(n)
                for stream, arrays in self.raw_arrays.items():
                    rends = np.cumsum(np.asarray(self.raw_counts(stream, metas), dtype=np.int64))
                    files[f"raw/{stream}/{ENDS}/.zarray"] = self._write_ends(stream, rends)
                    rn = int(rends[-1]) if len(rends) else 0
                    for name, arr in arrays.items():
                        files[f"raw/{stream}/data/{name}/.zarray"] = arr.meta_bytes(rn)
            self.publisher.publish(files, link=records)
        except OSError as exc:
            raise write_error(exc, what or f"publishing the episode records of {self.zarr_dir}") from exc
        self.attrs, self.native, self._meta_list = attrs, native, list(metas)
        self.ends = ends
        self.zarr_ends = ends.copy()
        n = self.n_frames
        for arr in self.arrays.values():
            arr.set_rows(n)
        for stream, arrays in self.raw_arrays.items():
            for arr in arrays.values():
                arr.set_rows(self.raw_committed(stream))
        for arr in self._ends_arrays.values():
            arr.set_rows(len(ends))
        self._pending.clear()
        for rel in self._withdrawn:
            shutil.rmtree(self.zarr_dir / rel, ignore_errors=True)
        self._withdrawn.clear()

    def published_names(self) -> list[str]:
        """The files a publish writes: root attributes, every ``.zarray`` (data, raw, episode ends)."""
        names = [ZATTRS, f"{ENDS}/.zarray", *(f"data/{k}/.zarray" for k in self.arrays)]
        for stream, arrays in self.raw_arrays.items():
            names += [f"raw/{stream}/{ENDS}/.zarray", *(f"raw/{stream}/data/{f}/.zarray" for f in arrays)]
        return names

    def _write_ends(self, stream: str, ends: np.ndarray) -> bytes:
        """Write the entries of an episode_ends that change (beyond what readers see, except in a
        repair) and return its ``.zarray`` with the new length."""
        arr = self._ends_arrays[stream]
        old_len = arr.shape[0]
        old = np.asarray(arr.read_range(0, min(old_len, len(ends))), dtype=np.int64)
        same = np.flatnonzero(old != ends[: len(old)])
        first = int(same[0]) if len(same) else len(old)
        if first < len(ends):
            arr.write_rows(first, ends[first:])
        return arr.meta_bytes(len(ends))

    def commit(self, meta: EpisodeMeta) -> int:
        """Append ``meta`` (with ``n_frames``/``raw_samples`` set) to the records: the commit point."""
        self.publish([*self.metas, meta], what=f"committing episode {meta.uuid} to {self.zarr_dir}")
        return self.n_episodes - 1

    def drop_staged(self) -> int:
        """Delete every chunk file past the published lengths and every unpublished array folder."""
        removed = 0
        handles = [*self.arrays.values(), *(a for s in self.raw_arrays.values() for a in s.values())]
        for arr in [*handles, *self._ends_arrays.values()]:
            removed += arr.drop_staged()
        for rel in sorted(self._pending, reverse=True):
            shutil.rmtree(self.zarr_dir / rel, ignore_errors=True)
        self._pending.clear()
        self.dirty = False
        return removed

    def drop_unpublished_folders(self) -> int:
        """Delete array folders that nothing publishes (left by a write that a crash interrupted): a
        folder whose ``.zarray`` is a link that does not resolve, or that holds only chunk files."""
        raw = self.zarr_dir / "raw"
        streams = sorted(os.listdir(raw)) if raw.is_dir() else []
        removed = 0
        for group in ["data", *(f"raw/{s}/data" for s in streams), *(f"raw/{s}/meta" for s in streams)]:
            base = self.zarr_dir / group
            for name in os.listdir(base) if base.is_dir() else []:
                if _unpublished(base / name):
                    shutil.rmtree(base / name, ignore_errors=True)
                    removed += 1
        for stream in streams:
            if stream not in self.raw_arrays and not (raw / stream / ENDS / ".zarray").exists():
                shutil.rmtree(raw / stream, ignore_errors=True)  # a stream whose first episode died
                removed += 1
        return removed

    def rollback(self) -> None:
        """Best effort: forget a write in flight, delete what it staged, clear the progress record."""
        try:
            zarr_written = any(isinstance(a, ZarrArray) for a in self.arrays.values())
            self.drop_staged()
            self.load()
            self.drop_unpublished_folders()
            if zarr_written:  # zarr cannot stage: its arrays grew in place, shrink them back
                self.publish()
            self.write_progress(None)
        except Exception as exc:  # e.g. still no disk space: the next open(mode="a") repairs
            self.dirty = True
            logger.warning(
                "could not roll back the uncommitted write in %s (%s); next open repairs it",
                self.zarr_dir,
                exc,
            )

    def create(self, attrs: Mapping[str, Any]) -> None:
        """Lay out a new, empty store (groups, an empty episode_ends, the root attributes)."""
        write_groups(self.zarr_dir)
        write_groups(self.zarr_dir, "data", "meta", "raw")
        (self.zarr_dir / ENDS).mkdir()
        self.attrs = dict(attrs)
        self.native = True
        self._ends_arrays = {"": self._pending_array(ENDS, ends_meta())}
        self.publish([])


def _unpublished(folder: Path) -> bool:
    if not folder.is_dir() or folder.is_symlink() or (folder / ".zgroup").exists():
        return False
    zarray = folder / ".zarray"
    if zarray.is_symlink():
        return not zarray.exists()
    names = os.listdir(folder)
    return not zarray.exists() and all(n.split(".", 1)[0].isdigit() or n.endswith(".partial") for n in names)


def store_write_failed(exc: StoreWriteError, n_episodes: int) -> StoreWriteError:
    """``exc`` restated for a bulk write: nothing of it was committed, the committed episodes are intact."""
    return type(exc)(
        exc.errno,
        f"{exc.strerror}; nothing of this episode was committed, committed episodes intact: {n_episodes}",
    )
