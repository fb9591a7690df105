"""Array I/O that bypasses zarr-python's per-call machinery: the store's fast read and write paths.

zarr-python 3 runs every call through an asyncio event loop in another thread; on a busy machine
that costs 1-4 ms per call, which dominates when one call reads or writes one small chunk. For
zarr-format-2 arrays on a local disk chunked along time only (the replay-buffer convention),
:class:`ChunkArray` reads and writes the chunk files and ``.zarray`` itself, with the array's own
numcodecs compressor and filters, so the files are exactly what zarr writes and reads. Each file is
written to a temporary name and renamed into place, so a crash leaves the old or the new file, never
half of one (zarr's local store does the same).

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


class ChunkArray:
    """A zarr-format-2 array chunked along time only, read and written through its files."""

    def __init__(self, array_dir: Path, name: str, meta: dict[str, Any]):
        self.array_dir = array_dir
        self.name = name  # e.g. "data/tactile_image", for messages
        self._meta = meta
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
    def open(cls, array_dir: Path, name: str) -> ChunkArray | None:
        """The array at ``array_dir``, or ``None`` if it is not plain zarr 2 chunked along time only."""
        try:
            meta = json.loads((array_dir / ".zarray").read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(meta.get("dtype"), str) or np.dtype(meta["dtype"]).hasobject:
            return None
        if list(meta["chunks"][1:]) != list(meta["shape"][1:]) or meta.get("order", "C") != "C":
            return None
        try:
            return cls(array_dir, name, meta)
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

    def decode_chunk(self, time_chunk: int) -> np.ndarray:
        """Decode one time chunk to its full chunk shape; a missing file reads as the fill value."""
        path = self.chunk_path(time_chunk)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            fill = 0 if self.fill_value is None else self.fill_value
            return np.full(self.chunks, fill, dtype=self.dtype)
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
            dest[...] = 0 if self.fill_value is None else self.fill_value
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
                    self._decode_frame_into(i, out[j])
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
    def write_rows(self, start: int, block: np.ndarray) -> None:
        """Write ``block`` at rows ``[start, start + len(block))``, growing the array to cover them."""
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
                chunk = (
                    self._tail[1]
                    if self._tail is not None and self._tail[0] == c
                    else self.decode_chunk(c).copy()
                )
                chunk[a - c0 : b - c0] = block[a - start : b - start]
            write_file_atomic(self.chunk_path(c), self.encode_chunk(chunk))
            self._tail = (c, chunk) if b < c1 else None
        if stop > self.shape[0]:
            self._set_rows(stop)

    def resize(self, rows: int) -> None:
        """Set the length to ``rows``; shrinking deletes the chunk files past the new end."""
        if rows == self.shape[0]:
            return
        old_chunks = self.n_chunks()
        self._set_rows(rows)
        self._tail = None
        for c in range(self.n_chunks(rows), old_chunks):
            self.chunk_path(c).unlink(missing_ok=True)

    def _set_rows(self, rows: int) -> None:
        self.shape = (rows, *self.shape[1:])
        self._meta["shape"] = list(self.shape)
        write_file_atomic(self.array_dir / ".zarray", json.dumps(self._meta, indent=4).encode())


class ZarrArray:
    """The :class:`ChunkArray` interface over zarr-python, for arrays in any other layout."""

    def __init__(self, array: zarr.Array, name: str):
        self._array = array
        self.name = name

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

    def resize(self, rows: int) -> None:
        if rows != self.shape[0]:
            self._array.resize((rows, *self.shape[1:]))


ArrayHandle = ChunkArray | ZarrArray


def open_handle(array: zarr.Array, array_dir: Path, name: str) -> ArrayHandle:
    """The fastest handle for ``array``: direct chunk I/O when its layout allows, zarr otherwise."""
    return ChunkArray.open(array_dir, name) or ZarrArray(
        array.with_config({"write_empty_chunks": True}), name
    )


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
