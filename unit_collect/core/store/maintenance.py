"""Whole-store operations: ``verify``, ``compact``, ``merge`` and ``info`` (and their pydantic reports).

They are reached through :class:`~unit_collect.core.store.EpisodeStore` methods and the
``unit-collect store ...`` commands.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numcodecs
import numpy as np
import zarr
from pydantic import BaseModel, Field

from unit_collect.core.store.chunks import (
    PARTIAL_SUFFIX,
    ArrayHandle,
    ChunkArray,
    open_handle,
    write_error,
    write_file_atomic,
)
from unit_collect.core.store.errors import (
    CorruptStoreError,
    FrameError,
    IncompatibleStoreError,
    StoreError,
    count_noun,
)
from unit_collect.core.store.meta import EpisodeMeta
from unit_collect.core.store.schema import KeySpec

if TYPE_CHECKING:
    from unit_collect.core.store.store import EpisodeStore

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------- verify
class Problem(BaseModel):
    """One finding of :func:`verify_store`."""

    severity: Literal["error", "warning"]
    where: str = Field(
        description="Array, chunk file or episode concerned, e.g. 'data/tactile_image/12.0.0.0'."
    )
    message: str


class VerifyReport(BaseModel):
    """Result of ``store.verify()``: ``ok`` is False when any problem is an error."""

    path: str
    ok: bool
    n_episodes: int
    n_frames: int
    chunks_checked: int = Field(
        description="Chunks decoded, or with decode=False (``--quick``) chunk files found on disk."
    )
    decoded: bool = Field(True, description="False for a quick check (chunk files listed, not decoded).")
    problems: list[Problem] = Field(default_factory=list)

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    def summary(self) -> str:
        """Human-readable lines for the CLI."""
        head = "OK" if self.ok else f"{len(self.errors)} ERROR(S)"
        lines = [
            f"{head}: {self.path}: {count_noun(self.n_episodes, 'episode')}, "
            f"{count_noun(self.n_frames, 'frame')}, "
            f"{count_noun(self.chunks_checked, 'chunk')} "
            f"{'decoded' if self.decoded else 'present (quick: not decoded)'}"
        ]
        lines += [f"  {p.severity}: {p.where}: {p.message}" for p in self.problems]
        return "\n".join(lines)


def _check_array(arr: ArrayHandle, n: int, decode: bool, native: bool, problems: list[Problem]) -> int:
    """Length, presence of every committed chunk file and (with ``decode``) its contents, of one array;
    returns the chunks checked."""
    name = arr.name
    if arr.shape[0] < n:
        problems.append(
            Problem(severity="error", where=name, message=f"has {arr.shape[0]} rows, committed {n}")
        )
        n = arr.shape[0]
    elif arr.shape[0] > n:
        problems.append(
            Problem(
                severity="warning",
                where=name,
                message=f"has {arr.shape[0] - n} uncommitted rows past {n} (a write in flight, or a crash: "
                "the next open with mode='a' repairs it)",
            )
        )
    if n == 0:
        return 0
    step = arr.chunks[0]
    n_chunks = math.ceil(n / step)
    if not isinstance(arr, ChunkArray):  # not plain zarr 2 time chunks: let zarr decode block by block
        if not decode:
            return 0
        for c in range(n_chunks):
            try:
                arr.read_range(c * step, min(n, (c + 1) * step))
            except Exception as exc:
                problems.append(
                    Problem(severity="error", where=f"{name} rows {c * step}..", message=str(exc))
                )
        return n_chunks
    present = set(os.listdir(arr.array_dir))  # one listing instead of a stat per chunk
    checked = 0
    for c in range(n_chunks):
        if arr.chunk_key(c) not in present:
            # We write every chunk; other writers may skip chunks equal to the fill value.
            severity: Literal["error", "warning"] = "error" if native else "warning"
            problems.append(
                Problem(
                    severity=severity,
                    where=f"{name}/{arr.chunk_key(c)}",
                    message=f"chunk file is missing (reads as fill value {arr.fill_value})",
                )
            )
            continue
        checked += 1
        if not decode:
            continue
        try:
            arr.decode_chunk(c)
        except CorruptStoreError as exc:
            problems.append(Problem(severity="error", where=f"{name}/{arr.chunk_key(c)}", message=str(exc)))
    return checked


def verify_store(store: EpisodeStore, *, decode: bool = True) -> VerifyReport:
    """Check episode ends, array lengths, metadata and (with ``decode``) every committed chunk."""
    problems: list[Problem] = []
    zdir = store.zarr_path
    n = store.n_frames
    ends = store.episode_ends
    zarr_ends = np.asarray(store._root["meta/episode_ends"][:], dtype=np.int64)
    if not np.array_equal(zarr_ends, ends):
        problems.append(
            Problem(
                severity="warning",
                where="meta/episode_ends",
                message=f"{len(zarr_ends)} entries differ from the {len(ends)} committed episode records "
                "(interrupted commit: the next open with mode='a' rewrites it)",
            )
        )
    if len(ends) and ends.min() < 0:
        problems.append(Problem(severity="error", where="meta/episode_ends", message="ends are negative"))
    elif len(ends) and np.any(np.diff(ends) < 0):
        problems.append(
            Problem(severity="error", where="meta/episode_ends", message="ends are not non-decreasing")
        )
    if not store.keys and n:
        problems.append(
            Problem(severity="error", where="data", message=f"no arrays but {n} committed frames")
        )
    chunks = 0
    for key in store.keys:
        chunks += _check_array(store._arrays[key], n, decode, store.is_native, problems)
    uuids = [m.uuid for m in store._metas]
    dups = sorted({u for u in uuids if uuids.count(u) > 1})
    if dups:
        problems.append(
            Problem(severity="error", where=".zattrs episodes", message=f"duplicate uuids {dups}")
        )
    for i, meta in enumerate(store._metas):
        if meta.trim is not None and meta.trim[1] > (meta.n_frames or 0):
            problems.append(
                Problem(severity="error", where=f"episode {i}", message=f"trim {meta.trim} past its end")
            )
    for stream in store.raw_streams:
        expected = store._raw_committed(stream)
        for arr in store._raw_arrays[stream].values():
            chunks += _check_array(arr, expected, decode, store.is_native, problems)
        rends = np.asarray(store._root[f"raw/{stream}/meta/episode_ends"][:], dtype=np.int64)
        want = np.cumsum([m.raw_samples.get(stream, 0) for m in store._metas]).astype(np.int64)
        if not np.array_equal(rends, want):
            problems.append(
                Problem(
                    severity="warning",
                    where=f"raw/{stream}/meta/episode_ends",
                    message="differs from the records",
                )
            )
    writing = store.path / ".unit_collect_writing.json"
    if writing.exists():
        try:
            pid = json.loads(writing.read_text()).get("pid")
        except ValueError:
            pid = None
        problems.append(
            Problem(
                severity="warning",
                where=str(writing),
                message=f"a write by pid {pid} is in flight or was interrupted (mode='a' open recovers it)",
            )
        )
    partial = sum(
        1 for _d, dirs, files in os.walk(zdir) for f in [*dirs, *files] if f.endswith(PARTIAL_SUFFIX)
    )
    if partial:
        problems.append(
            Problem(
                severity="warning",
                where=str(zdir),
                message=f"{partial} temporary files from interrupted writes",
            )
        )
    ok = not any(p.severity == "error" for p in problems)
    return VerifyReport(
        path=str(zdir),
        ok=ok,
        n_episodes=store.n_episodes,
        n_frames=n,
        chunks_checked=chunks,
        decoded=decode,
        problems=problems,
    )


# ---------------------------------------------------------------------------------------- info
class ArrayInfo(BaseModel):
    """One array of ``unit-collect store info``."""

    shape: list[int]
    dtype: str
    chunks: list[int]
    compressor: dict[str, Any] | None
    bytes_on_disk: int


class EpisodeBrief(BaseModel):
    """One line of ``unit-collect store info``."""

    index: int
    uuid: str
    object: str | None
    n_frames: int
    used_frames: int
    status: str
    deleted: bool
    recovered: bool
    duration_s: float | None
    rate_hz: float | None


class StoreInfo(BaseModel):
    """Summary of a store (``unit-collect store info --json`` prints this model)."""

    path: str
    native: bool
    n_episodes: int
    n_active: int
    n_deleted: int
    n_rejected: int
    n_recovered: int
    n_frames: int
    bytes_on_disk: int
    bytes_per_frame: float | None
    arrays: dict[str, ArrayInfo]
    raw_streams: dict[str, dict[str, ArrayInfo]]
    conventions: dict[str, Any] | None
    attributes: list[str]
    episodes: list[EpisodeBrief]

    def summary(self) -> str:
        """Human-readable lines for the CLI."""
        kind = "UniT Collect store" if self.native else "plain replay buffer (no UniT Collect metadata)"
        mb = self.bytes_on_disk / 1e6
        lines = [
            f"{self.path}: {kind}",
            f"  episodes: {self.n_episodes} ({self.n_active} active, {self.n_deleted} deleted, "
            f"{self.n_rejected} rejected, {self.n_recovered} recovered); frames: {self.n_frames}; "
            f"{mb:.1f} MB on disk"
            + (f" ({self.bytes_per_frame / 1e3:.1f} kB/frame)" if self.bytes_per_frame else ""),
        ]
        for key, a in self.arrays.items():
            codec = a.compressor.get("id") if a.compressor else "none"
            cname = f" {a.compressor['cname']}" if a.compressor and "cname" in a.compressor else ""
            lines.append(f"  data/{key}: {tuple(a.shape)} {a.dtype} chunks {tuple(a.chunks)} {codec}{cname}")
        for stream, fields in self.raw_streams.items():
            n = next(iter(fields.values())).shape[0] if fields else 0
            lines.append(f"  raw/{stream}: {n} samples, fields {', '.join(fields)}")
        if self.attributes:
            lines.append(f"  attributes: {', '.join(self.attributes)}")
        for e in self.episodes:
            flags = [e.status] + (["deleted"] if e.deleted else []) + (["recovered"] if e.recovered else [])
            rate = f" {e.rate_hz:.1f} Hz" if e.rate_hz else ""
            used = f" (trimmed to {e.used_frames})" if e.used_frames != e.n_frames else ""
            lines.append(
                f"  #{e.index:<4d} {e.uuid[:8]} {e.object or '-':<14s} {e.n_frames:6d} frames{used}{rate} "
                f"{','.join(flags)}"
            )
        return "\n".join(lines)


def dir_bytes(path: Path) -> int:
    """Total size of the files under ``path``, bytes."""
    return sum(os.path.getsize(os.path.join(d, f)) for d, _s, files in os.walk(path) for f in files)


def _array_info(arr: ArrayHandle, array_dir: Path) -> ArrayInfo:
    try:
        meta = json.loads((array_dir / ".zarray").read_text())
        compressor = meta.get("compressor")
    except (OSError, ValueError):
        compressor = None
    return ArrayInfo(
        shape=list(arr.shape),
        dtype=str(arr.dtype),
        chunks=list(arr.chunks),
        compressor=compressor,
        bytes_on_disk=dir_bytes(array_dir),
    )


def store_info(store: EpisodeStore) -> StoreInfo:
    """Gather :class:`StoreInfo` for a store."""
    zdir = store.zarr_path
    metas = store._metas
    arrays = {k: _array_info(store._arrays[k], zdir / "data" / k) for k in store.keys}
    raw = {
        s: {f: _array_info(a, zdir / "raw" / s / "data" / f) for f, a in store._raw_arrays[s].items()}
        for s in store.raw_streams
    }
    total = dir_bytes(zdir)
    data_bytes = sum(a.bytes_on_disk for a in arrays.values())
    briefs = []
    for i, m in enumerate(metas):
        sl = store.episode_slice(i)
        briefs.append(
            EpisodeBrief(
                index=i,
                uuid=m.uuid,
                object=m.object,
                n_frames=m.n_frames or 0,
                used_frames=sl.stop - sl.start,
                status=m.status,
                deleted=m.deleted,
                recovered=m.recovered,
                duration_s=m.duration_s,
                rate_hz=m.rate_hz,
            )
        )
    reserved = {"unit_collect", "conventions", "episodes"}
    return StoreInfo(
        path=str(zdir),
        native=store.is_native,
        n_episodes=store.n_episodes,
        n_active=len(store.active_episodes()),
        n_deleted=sum(m.deleted for m in metas),
        n_rejected=sum(m.status == "rejected" for m in metas),
        n_recovered=sum(m.recovered for m in metas),
        n_frames=store.n_frames,
        bytes_on_disk=total,
        bytes_per_frame=data_bytes / store.n_frames if store.n_frames else None,
        arrays=arrays,
        raw_streams=raw,
        conventions=store.conventions,
        attributes=sorted(k for k in store._attrs if k not in reserved),
        episodes=briefs,
    )


# ---------------------------------------------------------------------------------------- compact
def _shift_spans(spans: list[tuple[int, int]], start: int, stop: int) -> list[tuple[int, int]]:
    """Invalid spans re-expressed relative to a trim ``[start, stop)`` (clipped, empty ones dropped)."""
    out = []
    for a, b in spans:
        a2, b2 = max(a, start) - start, min(b, stop) - start
        if b2 > a2:
            out.append((a2, b2))
    return out


def _trimmed_meta(meta: EpisodeMeta, n_frames: int) -> dict[str, Any]:
    """Metadata of an episode once its trim is applied physically (store-managed counts cleared)."""
    start, stop = meta.trim or (0, n_frames)
    data = meta.model_dump()
    data.update(trim=None, invalid_spans=_shift_spans(meta.invalid_spans, start, stop))
    if meta.trim is not None:
        data["extra"] = {**meta.extra, "trimmed_from": [start, stop, n_frames]}
    return data


def _new_array_like(group: zarr.Group, name: str, src_dir: Path, rows: int, dst_dir: Path) -> ArrayHandle:
    """An empty copy of the array at ``src_dir`` (same chunks, dtype, codecs) with ``rows`` rows."""
    meta = json.loads((src_dir / ".zarray").read_text())
    compressor = numcodecs.get_codec(meta["compressor"]) if meta.get("compressor") else None
    filters = [numcodecs.get_codec(f) for f in (meta.get("filters") or [])] or None
    created = group.create_array(
        name,
        shape=(rows, *meta["shape"][1:]),
        chunks=tuple(meta["chunks"]),
        dtype=np.dtype(meta["dtype"]),
        compressors=compressor,
        filters=filters,
        fill_value=meta.get("fill_value"),
    )
    return open_handle(created, dst_dir, name)


def _copy_rows(src: ArrayHandle, dst: ArrayHandle, ranges: list[tuple[int, int]]) -> None:
    """Copy row ranges of ``src`` into ``dst`` back to back (chunk files copied as-is when 1 row each)."""
    at = 0
    files = isinstance(src, ChunkArray) and isinstance(dst, ChunkArray) and src.chunks[0] == 1
    for a, b in ranges:
        if files:
            for i in range(a, b):
                shutil.copyfile(src.chunk_path(i), dst.chunk_path(at + i - a))
        else:
            step = max(1, src.chunks[0]) * 16
            for s in range(a, b, step):
                e = min(b, s + step)
                dst.write_rows(at + s - a, src.read_range(s, e))
        at += b - a


def compact_store(store: EpisodeStore, *, drop_rejected: bool) -> int:
    """Rewrite ``store`` without deleted (and optionally rejected) episodes, trims applied."""
    metas = store._metas
    keep = [
        i for i, m in enumerate(metas) if not m.deleted and not (drop_rejected and m.status == "rejected")
    ]
    trimmed = any(metas[i].trim is not None for i in keep)
    removed = len(metas) - len(keep)
    if removed == 0 and not trimmed:
        logger.info("compact: nothing to do in %s", store.zarr_path)
        return 0
    zdir = store.zarr_path
    new_dir = zdir.with_name(zdir.name + ".compacting")
    old_dir = zdir.with_name(zdir.name + ".old")
    shutil.rmtree(new_dir, ignore_errors=True)
    slices = [store.episode_slice(i) for i in keep]
    ranges = [(s.start, s.stop) for s in slices]
    total = sum(b - a for a, b in ranges)
    try:
        root = zarr.open_group(str(new_dir), mode="w-", zarr_format=2)
        data = root.require_group("data")
        for key in store.keys:
            dst = _new_array_like(data, key, zdir / "data" / key, total, new_dir / "data" / key)
            _copy_rows(store._arrays[key], dst, ranges)
        new_metas = [
            EpisodeMeta.model_validate(_trimmed_meta(metas[i], metas[i].n_frames or 0)) for i in keep
        ]
        for m, (a, b) in zip(new_metas, ranges, strict=True):
            m.n_frames = b - a
        ends = np.cumsum([b - a for a, b in ranges]).astype(np.int64)
        meta_grp = root.require_group("meta")
        arr = meta_grp.create_array(
            "episode_ends", shape=(len(ends),), chunks=(65536,), dtype="int64", compressors=None
        )
        if len(ends):
            arr[:] = ends
        raw_grp = root.require_group("raw")
        for stream in store.raw_streams:
            counts = [m.raw_samples.get(stream, 0) for m in metas]
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
            rranges = [(int(starts[i]), int(starts[i] + counts[i])) for i in keep]
            sgrp = raw_grp.require_group(stream)
            sdata = sgrp.require_group("data")
            for field, src in store._raw_arrays[stream].items():
                rel = Path("raw", stream, "data", field)
                dst = _new_array_like(sdata, field, zdir / rel, sum(b - a for a, b in rranges), new_dir / rel)
                _copy_rows(src, dst, rranges)
            rends = np.cumsum([b - a for a, b in rranges]).astype(np.int64)
            rarr = sgrp.require_group("meta").create_array(
                "episode_ends", shape=(len(rends),), chunks=(65536,), dtype="int64", compressors=None
            )
            if len(rends):
                rarr[:] = rends
        attrs = dict(store._attrs)
        attrs["episodes"] = [m.to_json() for m in new_metas]
        if store._durable:
            os.sync()
        write_file_atomic(new_dir / ".zattrs", json.dumps(attrs, indent=1).encode(), fsync=store._durable)
    except OSError as exc:
        shutil.rmtree(new_dir, ignore_errors=True)
        raise write_error(exc, f"compacting {zdir} (the store is unchanged)") from exc
    except BaseException:
        shutil.rmtree(new_dir, ignore_errors=True)
        raise
    # Swap in the new copy; a crash between the renames is undone by the next open (mode="a").
    os.replace(zdir, old_dir)
    os.replace(new_dir, zdir)
    shutil.rmtree(old_dir, ignore_errors=True)
    logger.info("compacted %s: removed %d episodes, %d frames kept", zdir, removed, total)
    return removed


# ---------------------------------------------------------------------------------------- merge
class MergeReport(BaseModel):
    """Result of ``store.merge(other)``."""

    source: str
    added: list[int] = Field(default_factory=list, description="Indices of the new episodes in this store.")
    skipped_duplicates: list[str] = Field(default_factory=list, description="uuids already in this store.")
    skipped_deleted: int = 0
    skipped_empty: int = Field(0, description="Episodes with no frames (possible in other tools' stores).")


def check_mergeable(store: EpisodeStore, other: EpisodeStore) -> None:
    """Raise unless ``other``'s episodes can be appended to ``store``; reads only, writes nothing.

    Per-frame keys must match in name, shape and dtype (once both hold frames), and every raw stream
    both stores have must have the same fields. Either store may be open read-only, so a caller can
    check several sources against a destination, and against each other, before writing anything.
    """
    if other.zarr_path.resolve() == store.zarr_path.resolve():
        raise StoreError(f"cannot merge {store.zarr_path} into itself")
    where = f"cannot merge {other.zarr_path} into {store.zarr_path}"
    try:
        other.check_complete()
    except CorruptStoreError as exc:
        raise CorruptStoreError(f"{where}: {exc}") from exc
    if store.n_frames > 0 and other.n_frames > 0:
        mine = {k: store.spec(k) for k in store.keys}
        theirs = {k: other.spec(k) for k in other.keys}
        if mine != theirs:
            raise IncompatibleStoreError(
                f"{where}: keys/shapes/dtypes differ at {_differing(mine, theirs)} "
                f"(here: {_describe(mine)}; there: {_describe(theirs)})"
            )
    for stream in sorted(set(store.raw_streams) & set(other.raw_streams)):
        mine, theirs = _raw_stream_specs(store, stream), _raw_stream_specs(other, stream)
        if mine != theirs:
            raise IncompatibleStoreError(
                f"{where}: raw stream {stream!r} fields differ at {_differing(mine, theirs)} "
                f"(here: {_describe(mine)}; there: {_describe(theirs)})"
            )


def _raw_stream_specs(store: EpisodeStore, stream: str) -> dict[str, KeySpec]:
    return {k: KeySpec(tuple(a.shape[1:]), np.dtype(a.dtype)) for k, a in store._raw_arrays[stream].items()}


def _differing(mine: dict[str, KeySpec], theirs: dict[str, KeySpec]) -> list[str]:
    return sorted(set(mine) ^ set(theirs)) or [k for k in sorted(mine) if mine[k] != theirs.get(k)]


def merge_store(store: EpisodeStore, other: EpisodeStore | str | os.PathLike) -> MergeReport:
    """Append ``other``'s episodes to ``store`` (see :meth:`EpisodeStore.merge`)."""
    from unit_collect.core.store.store import EpisodeStore

    src = other if isinstance(other, EpisodeStore) else EpisodeStore.open(other, mode="r")
    try:
        check_mergeable(store, src)
        report = MergeReport(source=str(src.zarr_path))
        have = {m.uuid for m in store._metas}
        for i, meta in enumerate(src._metas):
            if meta.deleted:
                report.skipped_deleted += 1
                continue
            sl = src.episode_slice(i)
            if sl.stop == sl.start:  # nothing to store (other tools' stores may hold empty episodes)
                report.skipped_empty += 1
                continue
            # A plain source's uuids come from its episodes' contents (EpisodeStore._content_uuids), so
            # they identify the same episode in a copy of the source and in a re-run merge too.
            if meta.uuid in have:
                report.skipped_duplicates.append(meta.uuid)
                continue
            data = _trimmed_meta(meta, meta.n_frames or 0)
            data.update(n_frames=None, raw_samples={})
            if not src.is_native:
                data["extra"] = {**data["extra"], "merged_from": str(src.zarr_path), "source_index": i}
            try:
                index = _copy_episode(src, i, store, EpisodeMeta.model_validate(data))
            except FrameError as exc:
                raise IncompatibleStoreError(f"cannot merge episode {i} of {src.zarr_path}: {exc}") from exc
            if index is None:
                report.skipped_empty += 1
            else:
                report.added.append(index)
            have.add(meta.uuid)
        logger.info("merged %d episodes from %s into %s", len(report.added), src.zarr_path, store.zarr_path)
        return report
    finally:
        if src is not other:
            src.close()


MERGE_BLOCK_FRAMES = 64


def _copy_episode(src: EpisodeStore, i: int, dst: EpisodeStore, meta: EpisodeMeta) -> int | None:
    """Copy episode ``i`` of ``src`` (trimmed range, raw streams) into ``dst`` block by block, so
    memory stays bounded however long the episode; a crash mid-copy drops the partial copy."""
    sl = src.episode_slice(i)
    with dst._begin(meta, flush_frames=MERGE_BLOCK_FRAMES, recoverable=False) as ep:
        for start in range(sl.start, sl.stop, MERGE_BLOCK_FRAMES):
            stop = min(sl.stop, start + MERGE_BLOCK_FRAMES)
            block = {k: src.read_range(k, start, stop) for k in src.keys}
            for j in range(stop - start):
                ep.append({k: v[j] for k, v in block.items()})
        for stream in src.raw_streams:
            if src._metas[i].raw_samples.get(stream, 0) > 0:
                ep.extend_raw(stream, src.raw(stream, i))
    return ep.index  # None for an empty episode (nothing is stored)


def _describe(specs: dict[str, Any]) -> str:
    return ", ".join(f"{k} {s.shape} {s.dtype}" for k, s in sorted(specs.items()))
