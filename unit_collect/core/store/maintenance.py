"""Whole-store operations: ``compact``, ``merge`` and ``info`` (and their pydantic reports); ``verify``
is :mod:`unit_collect.core.store.verify`.

They work on :class:`~unit_collect.core.store.table.ArrayTable` objects and are reached through
:class:`~unit_collect.core.store.EpisodeStore` methods and the ``unit-collect store ...`` commands.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from unit_collect.core.store.chunks import ArrayHandle, ChunkArray, write_error
from unit_collect.core.store.errors import (
    CorruptStoreError,
    FrameError,
    IncompatibleStoreError,
    StoreError,
)
from unit_collect.core.store.layout import RESERVED_ATTRS, ZARR_NAME
from unit_collect.core.store.meta import EpisodeMeta
from unit_collect.core.store.publish import exchange_dirs
from unit_collect.core.store.schema import KeySpec
from unit_collect.core.store.table import ArrayTable
from unit_collect.core.store.writer import EpisodeWriter

logger = logging.getLogger(__name__)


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
    """Total size of the files under ``path``, bytes (links count as their own small size)."""
    return sum(os.lstat(os.path.join(d, f)).st_size for d, _s, files in os.walk(path) for f in files)


def _array_info(arr: ArrayHandle, array_dir: Path) -> ArrayInfo:
    return ArrayInfo(
        shape=list(arr.shape),
        dtype=str(arr.dtype),
        chunks=list(arr.chunks),
        compressor=arr.meta.get("compressor"),
        bytes_on_disk=dir_bytes(array_dir),
    )


def store_info(table: ArrayTable) -> StoreInfo:
    """Gather :class:`StoreInfo` for a store."""
    zdir = table.zarr_dir
    metas = table.metas
    arrays = {k: _array_info(table.arrays[k], zdir / "data" / k) for k in table.keys}
    raw = {
        s: {f: _array_info(a, zdir / "raw" / s / "data" / f) for f, a in table.raw_arrays[s].items()}
        for s in table.raw_streams
    }
    total = dir_bytes(zdir)
    data_bytes = sum(a.bytes_on_disk for a in arrays.values())
    n_frames = table.n_frames
    briefs = []
    for i, m in enumerate(metas):
        sl = table.episode_slice(i)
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
    return StoreInfo(
        path=str(zdir),
        native=table.native,
        n_episodes=table.n_episodes,
        n_active=sum(m.is_active for m in metas),
        n_deleted=sum(m.deleted for m in metas),
        n_rejected=sum(m.status == "rejected" for m in metas),
        n_recovered=sum(m.recovered for m in metas),
        n_frames=n_frames,
        bytes_on_disk=total,
        bytes_per_frame=data_bytes / n_frames if n_frames else None,
        arrays=arrays,
        raw_streams=raw,
        conventions=table.attrs.get("conventions"),
        attributes=sorted(k for k in table.attrs if k not in RESERVED_ATTRS),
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


def _copy_rows(src: ArrayHandle, dst: ArrayHandle, ranges: list[tuple[int, int]]) -> None:
    """Copy row ranges of ``src`` into ``dst`` back to back (chunk files copied as-is when 1 row each)."""
    at = 0
    same = isinstance(src, ChunkArray) and isinstance(dst, ChunkArray) and src.chunks[0] == 1
    files = same and src.meta.get("compressor") == dst.meta.get("compressor")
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


def compact_store(table: ArrayTable, *, drop_rejected: bool) -> int:
    """Rewrite a store without deleted (and optionally rejected) episodes, trims applied; returns how
    many episodes were removed. The copy is built beside the store and swapped in atomically."""
    metas = table.metas
    keep = [
        i for i, m in enumerate(metas) if not m.deleted and not (drop_rejected and m.status == "rejected")
    ]
    trimmed = any(metas[i].trim is not None for i in keep)
    removed = len(metas) - len(keep)
    if removed == 0 and not trimmed:
        logger.info("compact: nothing to do in %s", table.zarr_dir)
        return 0
    zdir = table.zarr_dir
    new_dir = zdir.with_name(zdir.name + ".compacting")
    shutil.rmtree(new_dir, ignore_errors=True)
    ranges = [(s.start, s.stop) for s in (table.episode_slice(i) for i in keep)]
    new_metas = [EpisodeMeta.model_validate(_trimmed_meta(metas[i], metas[i].n_frames or 0)) for i in keep]
    for m, (a, b) in zip(new_metas, ranges, strict=True):
        m.n_frames = b - a
    try:
        new = ArrayTable(table.dataset_dir, new_dir, "a", durable=table.durable)
        new.create({k: v for k, v in table.attrs.items() if k != "episodes"})
        for key in table.keys:
            dst = new.add_array_like(f"data/{key}", table.arrays[key])
            _copy_rows(table.arrays[key], dst, ranges)
        for stream in table.raw_streams:
            counts = table.raw_counts(stream)
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
            rranges = [(int(starts[i]), int(starts[i] + counts[i])) for i in keep]
            for name, src in table.raw_arrays[stream].items():
                _copy_rows(src, new.add_array_like(f"raw/{stream}/data/{name}", src), rranges)
        new.publish(new_metas)
    except OSError as exc:
        shutil.rmtree(new_dir, ignore_errors=True)
        raise write_error(exc, f"compacting {zdir} (the store is unchanged)") from exc
    except BaseException:
        shutil.rmtree(new_dir, ignore_errors=True)
        raise
    _swap_in(new_dir, zdir)
    logger.info(
        "compacted %s: removed %d episodes, %d frames kept", zdir, removed, sum(b - a for a, b in ranges)
    )
    return removed


def _swap_in(new_dir: Path, zdir: Path) -> None:
    """Put the compacted copy in place of the store: one atomic exchange where the system has it (the
    old copy then sits at the temporary name, deleted next), else two renames that a crash between
    is undone by the next open (mode="a")."""
    if not exchange_dirs(new_dir, zdir):
        old_dir = (
            zdir.with_name(ZARR_NAME + ".old")
            if zdir.name == ZARR_NAME
            else zdir.with_name(zdir.name + ".old")
        )
        os.replace(zdir, old_dir)
        os.replace(new_dir, zdir)
        new_dir = old_dir
    shutil.rmtree(new_dir, ignore_errors=True)


# ---------------------------------------------------------------------------------------- merge
class MergeReport(BaseModel):
    """Result of ``store.merge(other)``."""

    source: str
    added: list[int] = Field(default_factory=list, description="Indices of the new episodes in this store.")
    skipped_duplicates: list[str] = Field(default_factory=list, description="uuids already in this store.")
    skipped_deleted: int = 0
    skipped_empty: int = Field(0, description="Episodes with no frames (possible in other tools' stores).")


def check_mergeable(store: ArrayTable, other: ArrayTable) -> None:
    """Raise unless ``other``'s episodes can be appended to ``store``; reads only, writes nothing.

    Per-frame keys must match in name, shape and dtype (once both hold frames), and every raw stream
    both stores have must have the same fields. Either store may be open read-only, so a caller can
    check several sources against a destination, and against each other, before writing anything.
    """
    if other.zarr_dir.resolve() == store.zarr_dir.resolve():
        raise StoreError(f"cannot merge {store.zarr_dir} into itself")
    where = f"cannot merge {other.zarr_dir} into {store.zarr_dir}"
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
        mine, theirs = store.raw_stream_specs(stream), other.raw_stream_specs(stream)
        if mine != theirs:
            raise IncompatibleStoreError(
                f"{where}: raw stream {stream!r} fields differ at {_differing(mine, theirs)} "
                f"(here: {_describe(mine)}; there: {_describe(theirs)})"
            )


def _differing(mine: dict[str, KeySpec], theirs: dict[str, KeySpec]) -> list[str]:
    return sorted(set(mine) ^ set(theirs)) or [k for k in sorted(mine) if mine[k] != theirs.get(k)]


def merge_store(store: ArrayTable, src: ArrayTable) -> MergeReport:
    """Append ``src``'s episodes to ``store`` (see :meth:`EpisodeStore.merge`)."""
    check_mergeable(store, src)
    report = MergeReport(source=str(src.zarr_dir))
    have = {m.uuid for m in store.metas}
    for i, meta in enumerate(src.metas):
        if meta.deleted:
            report.skipped_deleted += 1
            continue
        sl = src.episode_slice(i)
        if sl.stop == sl.start:  # nothing to store (other tools' stores may hold empty episodes)
            report.skipped_empty += 1
            continue
        # A plain source's uuids come from its episodes' contents (adopt.content_uuids), so they
        # identify the same episode in a copy of the source and in a re-run merge too.
        if meta.uuid in have:
            report.skipped_duplicates.append(meta.uuid)
            continue
        data = _trimmed_meta(meta, meta.n_frames or 0)
        data.update(n_frames=None, raw_samples={})
        if not src.native:
            data["extra"] = {**data["extra"], "merged_from": str(src.zarr_dir), "source_index": i}
        try:
            index = _copy_episode(src, i, store, EpisodeMeta.model_validate(data))
        except FrameError as exc:
            raise IncompatibleStoreError(f"cannot merge episode {i} of {src.zarr_dir}: {exc}") from exc
        if index is None:
            report.skipped_empty += 1
        else:
            report.added.append(index)
        have.add(meta.uuid)
    logger.info("merged %d episodes from %s into %s", len(report.added), src.zarr_dir, store.zarr_dir)
    return report


MERGE_BLOCK_FRAMES = 64


def _copy_episode(src: ArrayTable, i: int, dst: ArrayTable, meta: EpisodeMeta) -> int | None:
    """Copy episode ``i`` of ``src`` (trimmed range, raw streams) into ``dst`` block by block, so
    memory stays bounded however long the episode; a crash mid-copy drops the partial copy."""
    sl = src.episode_slice(i)
    dst.writer = EpisodeWriter(dst, meta, flush_frames=MERGE_BLOCK_FRAMES, recoverable=False)
    with dst.writer as ep:
        for start in range(sl.start, sl.stop, MERGE_BLOCK_FRAMES):
            stop = min(sl.stop, start + MERGE_BLOCK_FRAMES)
            block = {k: src.read_range(k, start, stop) for k in src.keys}
            for j in range(stop - start):
                ep.append({k: v[j] for k, v in block.items()})
        for stream in src.raw_streams:
            if src.metas[i].raw_samples.get(stream, 0) > 0:
                ep.extend_raw(stream, src.raw(stream, i))
    return ep.index  # None for an empty episode (nothing is stored)


def _describe(specs: dict[str, Any]) -> str:
    return ", ".join(f"{k} {s.shape} {s.dtype}" for k, s in sorted(specs.items()))
