"""Array I/O that bypasses zarr-python's per-call machinery: the store's fast read and write paths.

zarr-python 3 runs every call through an asyncio event loop in another thread; on a busy machine
that costs 1-4 ms per call, which dominates when one call reads or writes one small chunk. For
zarr-format-2 arrays on a local disk chunked along time only (the replay-buffer convention),
:class:`ChunkArray` reads and writes the chunk files itself, with the array's own numcodecs compressor
and filters, so the files are exactly what zarr writes and reads. Each file is written to a temporary
name and renamed into place, so a crash leaves the old or the new file, never half of one.

Staging: :meth:`ChunkArray.write_rows` writes rows past the array's published length without growing
it; the ``.zarray`` (the length peers see) changes only when the store publishes a commit
(:mod:`unit_collect.core.store.publish`). Rows past the length are invisible to every zarr reader;
:meth:`ChunkArray.drop_chunks_past` deletes their chunk files when a write is rolled back.

A chunk file missing inside the published length is a :class:`CorruptStoreError` naming the array,
the chunk file and its frames when the array is ``strict`` (our stores: we write every chunk); other
writers may skip chunks equal to the fill value, so there it reads as the fill value, as zarr does.

Arrays in any other layout (chunked across frames too, zarr format 3, object dtypes) go through
:class:`ZarrArray`, the same interface on top of zarr-python.
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr
from numcodecs.abc import Codec

from unit_collect.core.store.errors import CorruptStoreError, DiskFullError, StoreWriteError

PARTIAL_SUFFIX = ".partial"


def array_meta(
    shape: tuple[int, ...],
    chunks: tuple[int, ...],
    dtype: np.dtype,
    compressor: Codec | None,
    *,
    filters: list[Codec] | None = None,
    fill_value: Any = 0,
) -> dict[str, Any]:
    """The ``.zarray`` document of a zarr format 2 array (what zarr-python writes for these settings)."""
    dtype = np.dtype(dtype)
    return {
        "shape": list(shape),
        "chunks": list(chunks),
        "dtype": dtype.str,
        "fill_value": None if fill_value is None else dtype.type(fill_value).item(),
        "order": "C",
        "filters": [f.get_config() for f in filters] if filters else None,
        "dimension_separator": ".",
        "compressor": compressor.get_config() if compressor is not None else None,
        "zarr_format": 2,
    }


def read_zarray(array_dir: Path) -> dict[str, Any] | None:
    """The ``.zarray`` document at ``array_dir``, or ``None`` if there is none (or it is not JSON)."""
    try:
        return json.loads((array_dir / ".zarray").read_text())
    except (OSError, ValueError):
        return None


def chunk_index(name: str) -> int | None:
    """The time-chunk index of a chunk file (or nested chunk folder) name, ``None`` for other files."""
    head = name.split(".", 1)[0]
    return int(head) if head.isdigit() and not name.endswith(PARTIAL_SUFFIX) else None


def drop_chunks_past(array_dir: Path, step: int, rows: int) -> int:
    """Delete the chunk files (and nested chunk folders) of time chunks wholly past ``rows``; returns
    how many. Rows past an array's length are staged or left over: nobody may read them."""
    first = math.ceil(rows / step)
    removed = 0
    try:
        names = os.listdir(array_dir)
    except FileNotFoundError:
        return 0
    for name in names:
        c = chunk_index(name)
        if c is None or c < first:
            continue
        path = array_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed += 1
    return removed


class ChunkArray:
    """A zarr-format-2 array chunked along time only, read and written through its files.

    ``shape[0]`` is the published length (what zarr readers see); rows past it are staged."""

    def __init__(self, array_dir: Path, name: str, meta: dict[str, Any], *, strict: bool = False):
        self.array_dir = array_dir
        self.name = name  # e.g. "data/tactile_image", for messages
        self.meta = dict(meta)
        self.strict = strict
        self.shape: tuple[int, ...] = tuple(meta["shape"])
        self.chunks: tuple[int, ...] = tuple(meta["chunks"])
        self.dtype = np.dtype(meta["dtype"])
        self.order: str = meta.get("order", "C")
        self.fill_value = meta.get("fill_value")
        self.separator: str = meta.get("dimension_separator") or "."
        self.compressor: Codec | None = (
            numcodecs.get_codec(meta["compressor"]) if meta.get("compressor") else None
        )
        self.filters = tuple(numcodecs.get_codec(f) for f in (meta.get("filters") or ()))
        # The last, partly filled chunk of a live write, kept so appends need not decode it again.
        self._tail: tuple[int, np.ndarray] | None = None

    @classmethod
    def open(
        cls, array_dir: Path, name: str, meta: dict[str, Any] | None = None, *, strict: bool = False
    ) -> ChunkArray | None:
        """The array at ``array_dir`` (``meta``: its ``.zarray`` if already read), or ``None`` if it is
        not plain zarr 2 chunked along time only."""
        meta = meta if meta is not None else read_zarray(array_dir)
        if meta is None or not isinstance(meta.get("dtype"), str) or np.dtype(meta["dtype"]).hasobject:
            return None
        if list(meta["chunks"][1:]) != list(meta["shape"][1:]) or meta.get("order", "C") != "C":
            return None
        try:
            return cls(array_dir, name, meta, strict=strict)
        except (ValueError, KeyError, TypeError):
            return None

    # ------------------------------------------------------------------ chunk files
    @property
    def frame_shape(self) -> tuple[int, ...]:
        return self.shape[1:]

    def chunk_key(self, time_chunk: int) -> str:
        """The chunk file name of time chunk ``time_chunk`` (e.g. ``"12.0.0.0"``)."""
        return self.separator.join([str(time_chunk)] + ["0"] * (len(self.shape) - 1))

    def chunk_path(self, time_chunk: int) -> Path:
        return self.array_dir / self.chunk_key(time_chunk)

    def n_chunks(self, rows: int | None = None) -> int:
        """Time chunks that hold ``rows`` rows (default: the array's length)."""
        return math.ceil((self.shape[0] if rows is None else rows) / self.chunks[0])

    def _missing(self, time_chunk: int) -> np.ndarray:
        """What a missing chunk file reads as: an error naming it (strict), or zarr's fill value."""
        if self.strict:
            step = self.chunks[0]
            first, last = time_chunk * step, min((time_chunk + 1) * step, self.shape[0]) - 1
            frames = f"frame {first}" if first == last else f"frames {first}..{last}"
            raise CorruptStoreError(
                f"chunk file {self.name}/{self.chunk_key(time_chunk)} is missing "
                f"({self.chunk_path(time_chunk)}): "
                f"{frames} of {self.name} cannot be read (run `unit-collect store verify`)"
            )
        fill = 0 if self.fill_value is None else self.fill_value
        return np.full(self.chunks, fill, dtype=self.dtype)

    def decode_chunk(self, time_chunk: int) -> np.ndarray:
        """Decode one time chunk to its full chunk shape (a missing file: see :meth:`_missing`)."""
        path = self.chunk_path(time_chunk)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return self._missing(time_chunk)
        try:
            data: Any = raw
            if self.compressor is not None:
                data = self.compressor.decode(data)
            for codec in reversed(self.filters):
                data = codec.decode(data)
            flat = np.frombuffer(memoryview(np.ascontiguousarray(data)).cast("B"), dtype=self.dtype)
            return flat.reshape(self.chunks)
        except Exception as exc:  # numcodecs raises many types for a damaged buffer
            raise CorruptStoreError(
                f"cannot decode chunk {self.name}/{self.chunk_key(time_chunk)} ({path}): {exc}"
            ) from exc

    def _decode_frame_into(self, time_chunk: int, dest: np.ndarray) -> None:
        """Decode a 1-frame chunk straight into ``dest`` (saves an allocation and a copy per frame)."""
        if self.filters or self.compressor is None or not dest.flags.c_contiguous:
            dest[...] = self.decode_chunk(time_chunk)[0]
            return
        path = self.chunk_path(time_chunk)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            dest[...] = self._missing(time_chunk)[0]
            return
        try:
            self.compressor.decode(raw, out=dest)
        except Exception as exc:  # numcodecs raises many types for a damaged buffer
            raise CorruptStoreError(
                f"cannot decode chunk {self.name}/{self.chunk_key(time_chunk)} ({path}): {exc}"
            ) from exc

    def encode_chunk(self, chunk: np.ndarray) -> bytes:
        """Encode one full chunk exactly as zarr format 2 does."""
        data: Any = np.ascontiguousarray(chunk, dtype=self.dtype)
        for codec in self.filters:
            data = codec.encode(data)
        if self.compressor is not None:
            data = self.compressor.encode(data)
        return data if isinstance(data, bytes) else bytes(data)

    # ------------------------------------------------------------------ reads
    def read_rows(self, indices: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Rows ``indices`` along time (any order), decoding every needed chunk once."""
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if out is None:
            out = np.empty((len(indices), *self.frame_shape), dtype=self.dtype)
        step = self.chunks[0]
        if step == 1:
            # Horizon windows repeat frames (overlaps, padded edges): copy a row already decoded.
            first: dict[int, int] = {}
            for j, i in enumerate(indices.tolist()):
                k = first.setdefault(i, j)
                if k == j:
                    self._decode_frame_into(i, out[j : j + 1].reshape(self.frame_shape))  # a view, 0-d too
                else:
                    out[j] = out[k]
            return out
        # Group the requested rows by chunk (sort once: O(n log n) even for whole-array reads).
        chunk_ids = indices // step
        order = np.argsort(chunk_ids, kind="stable")
        for sel in np.split(order, np.flatnonzero(np.diff(chunk_ids[order])) + 1):
            if len(sel):
                c = int(chunk_ids[sel[0]])
                out[sel] = self.decode_chunk(c)[indices[sel] - c * step]
        return out

    def read_range(self, start: int, stop: int) -> np.ndarray:
        """Rows ``[start, stop)``."""
        return self.read_rows(np.arange(start, stop, dtype=np.int64))

    # ------------------------------------------------------------------ writes
    def _chunk_to_update(self, time_chunk: int) -> np.ndarray:
        """The current content of a chunk a write only partly covers."""
        if self._tail is not None and self._tail[0] == time_chunk:
            return self._tail[1]
        if time_chunk < self.n_chunks() or self.chunk_path(time_chunk).exists():
            return self.decode_chunk(time_chunk).copy()  # published rows, or rows staged earlier
        fill = 0 if self.fill_value is None else self.fill_value
        return np.full(self.chunks, fill, dtype=self.dtype)

    def write_rows(self, start: int, block: np.ndarray) -> None:
        """Write ``block`` at rows ``[start, start + len(block))`` without changing the published length
        (rows past it stay invisible until the store publishes them)."""
        n = len(block)
        if n == 0:
            return
        step = self.chunks[0]
        stop = start + n
        for c in range(start // step, (stop - 1) // step + 1):
            c0, c1 = c * step, (c + 1) * step
            a, b = max(start, c0), min(stop, c1)
            if a == c0 and b == c1:
                chunk = block[a - start : b - start]
            else:
                chunk = self._chunk_to_update(c)
                chunk[a - c0 : b - c0] = block[a - start : b - start]
            write_file_atomic(self.chunk_path(c), self.encode_chunk(chunk))
            self._tail = (c, chunk) if b < c1 else None

    def set_rows(self, rows: int) -> None:
        """Take ``rows`` as the published length (after the store published it)."""
        self.shape = (rows, *self.shape[1:])
        self.meta["shape"] = list(self.shape)

    def meta_bytes(self, rows: int) -> bytes:
        """The ``.zarray`` document with length ``rows`` (what a publish writes)."""
        return json.dumps({**self.meta, "shape": [rows, *self.shape[1:]]}, indent=4).encode()

    def drop_staged(self) -> int:
        """Forget staged rows and delete the chunk files wholly past the published length."""
        self._tail = None
        return drop_chunks_past(self.array_dir, self.chunks[0], self.shape[0])


class ZarrArray:
    """The :class:`ChunkArray` interface over zarr-python, for arrays in any other layout.

    zarr cannot write past an array's length, so rows written here are visible to other readers
    before the commit publishes them (only stores written by other tools have such arrays)."""

    def __init__(self, array_dir: Path, name: str, meta: dict[str, Any]):
        self.array_dir = array_dir
        self.name = name
        self.meta = dict(meta)
        self.strict = False
        self._array = self._open()

    def _open(self) -> Any:
        arr = zarr.open_array(str(self.array_dir), mode="r+" if os.access(self.array_dir, os.W_OK) else "r")
        return arr.with_config({"write_empty_chunks": True})

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self._array.shape)

    @property
    def chunks(self) -> tuple[int, ...]:
        return tuple(self._array.chunks)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self._array.dtype)

    @property
    def fill_value(self) -> Any:
        return self.meta.get("fill_value")

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return self.shape[1:]

    def read_rows(self, indices: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        result = np.asarray(self._array.get_orthogonal_selection((np.asarray(indices, dtype=np.int64),)))
        if out is None:
            return result
        out[...] = result
        return out

    def read_range(self, start: int, stop: int) -> np.ndarray:
        return np.asarray(self._array[start:stop])

    def write_rows(self, start: int, block: np.ndarray) -> None:
        stop = start + len(block)
        if stop > self.shape[0]:
            self._array.resize((stop, *self.shape[1:]))
        self._array[start:stop] = block

    def set_rows(self, rows: int) -> None:
        self.meta["shape"] = [rows, *self.meta["shape"][1:]]
        self._array = self._open()  # the publish rewrote .zarray: read the length again

    def meta_bytes(self, rows: int) -> bytes:
        return json.dumps({**self.meta, "shape": [rows, *self.meta["shape"][1:]]}, indent=4).encode()

    def drop_staged(self) -> int:
        return drop_chunks_past(self.array_dir, self.chunks[0], int(self.meta["shape"][0]))


ArrayHandle = ChunkArray | ZarrArray


def open_handle(array_dir: Path, name: str, meta: dict[str, Any], *, strict: bool = False) -> ArrayHandle:
    """The fastest handle for the array at ``array_dir`` (``meta``: its ``.zarray``): direct chunk I/O
    when its layout allows, zarr otherwise."""
    return ChunkArray.open(array_dir, name, meta, strict=strict) or ZarrArray(array_dir, name, meta)


def write_file_atomic(path: Path, data: bytes, *, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename, so a reader or a crash sees the
    old file or the new one, never half of one. ``fsync`` also flushes the file and the directory."""
    tmp = path.with_name(f"{path.name}.{uuid.uuid4().hex[:12]}{PARTIAL_SUFFIX}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if fsync:  # make the rename itself durable too
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def remove_partial_files(root: Path) -> int:
    """Delete temporary files and directories left by writes that a crash interrupted; returns how many."""
    removed = 0
    for dirpath, dirnames, filenames in os.walk(root):
        for name in [d for d in dirnames if d.endswith(PARTIAL_SUFFIX)]:
            shutil.rmtree(Path(dirpath, name), ignore_errors=True)
            dirnames.remove(name)
            removed += 1
        for name in filenames:
            if name.endswith(PARTIAL_SUFFIX):
                Path(dirpath, name).unlink(missing_ok=True)
                removed += 1
    return removed


def write_error(exc: OSError, what: str) -> StoreWriteError:
    """Wrap an ``OSError`` from a write into the store's error, naming what was being written."""
    cls = DiskFullError if exc.errno == errno.ENOSPC else StoreWriteError
    reason = "the disk is full" if exc.errno == errno.ENOSPC else str(exc)
    return cls(exc.errno or errno.EIO, f"{what} failed: {reason}")
