"""Repair on ``open(mode="a")``: finish or undo what a writer killed mid-write left.

Peers never need it (a crash leaves the last published state, which is whole); our writer does: it
recovers a live episode's flushed frames as an episode marked ``recovered`` (or commits a whole one
that died during its publish), drops a partial bulk write, deletes staged chunk files and temporary
files, and takes over files that other tools wrote in place of our links.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from typing import Any

import numpy as np

from unit_collect.core import conventions as cv
from unit_collect.core.store.chunks import PARTIAL_SUFFIX, remove_partial_files
from unit_collect.core.store.errors import CorruptStoreError
from unit_collect.core.store.layout import WRITING_NAME
from unit_collect.core.store.meta import EpisodeMeta
from unit_collect.core.store.table import ArrayTable
from unit_collect.core.store.writer import measured_timing, with_counts

logger = logging.getLogger(__name__)


def repair(table: ArrayTable) -> None:
    """Restore ``len(data/*) == episode_ends[-1]`` (published) after a crash; recover a live episode."""
    record: dict[str, Any] | None = None
    removed = table.publisher.remove_stale()
    if table.writing_path.exists():
        try:
            record = json.loads(table.writing_path.read_text())
        except ValueError:
            record = {}
        removed += remove_partial_files(table.zarr_dir)
        for p in table.dataset_dir.glob(f"{WRITING_NAME}.*{PARTIAL_SUFFIX}"):
            p.unlink(missing_ok=True)
            removed += 1
    if record:
        _recover(table, record)
    short = [a for a in table.arrays.values() if a.shape[0] < table.n_frames]
    if short and table.native:
        raise CorruptStoreError(
            f"{table.zarr_dir}/{short[0].name} has {short[0].shape[0]} frames but the committed "
            f"episodes need {table.n_frames}: committed frames are missing (run `unit-collect store verify`)"
        )
    if _needs_publish(table):
        table.publish(what=f"repairing {table.zarr_dir}")
    removed += table.drop_staged() + table.drop_unpublished_folders()
    if removed:
        logger.info(
            "removed %d files and folders left by an interrupted write in %s", removed, table.zarr_dir
        )
    if record is not None:
        table.write_progress(None)


def _needs_publish(table: ArrayTable) -> bool:
    """True when what is published disagrees with the records (an older version's crash, or arrays
    another tool grew or wrote in place of our links)."""
    if not table.native:
        return False
    n = table.n_frames
    if any(a.shape[0] != n for a in table.arrays.values()):
        return True
    if not np.array_equal(table.zarr_ends, table.ends):
        return True
    for stream, arrays in table.raw_arrays.items():
        rn = table.raw_committed(stream)
        rends = np.cumsum(table.raw_counts(stream)).astype(np.int64)
        on_disk = np.asarray(table.ends_array(stream).read_range(0, table.ends_array(stream).shape[0]))
        if any(a.shape[0] != rn for a in arrays.values()) or not np.array_equal(on_disk, rends):
            return True
    return not table.publisher.is_linked() or not table.publisher.all_linked(table.published_names())


def _recover(table: ArrayTable, record: Mapping[str, Any]) -> None:
    """Commit the flushed frames of a live episode whose writer died (``recovered``), or the whole
    episode when it died while publishing it."""
    frames = int(record.get("frames", 0))
    start = int(record.get("start", -1))
    kind = record.get("kind")
    if kind == "edit":
        return  # a metadata edit: its publish is atomic, only temporary files were left
    if kind == "live" and any(m.uuid == record.get("uuid") for m in table.meta_list):
        return  # it died after its publish: committed already
    if kind != "live" or frames <= 0 or start != table.n_frames:
        logger.warning("dropping an interrupted %s write in %s", kind or "unknown", table.zarr_dir)
        return
    table.restore_pending(record.get("arrays", {}))
    raw_counts = {s: int(v["samples"]) for s, v in record.get("raw", {}).items()}
    missing = _missing_staged(table, start, frames, raw_counts)
    if missing:
        logger.warning("cannot recover the interrupted episode (incomplete arrays %s): dropping it", missing)
        return
    final = record.get("final")
    if final is not None and int(final.get("n_frames") or 0) == frames:
        meta = EpisodeMeta.model_validate(final)  # flushed whole, died while publishing: commit it as is
    else:
        try:
            meta = EpisodeMeta.model_validate(record["meta"])
        except (KeyError, ValueError):
            meta = EpisodeMeta()
        ts = None
        if cv.TIMESTAMP_KEY in table.arrays:
            ts = np.asarray(
                table.arrays[cv.TIMESTAMP_KEY].read_range(start, start + frames), dtype=np.float64
            )
        duration, rate = measured_timing(ts)
        meta = with_counts(
            meta,
            frames,
            raw_counts,
            duration if duration is not None else meta.duration_s,
            rate if rate is not None else meta.rate_hz,
            recovered=True,
        )
    table.commit(meta)
    logger.warning("recovered %d frames of interrupted episode %s in %s", frames, meta.uuid, table.zarr_dir)


def _missing_staged(table: ArrayTable, start: int, frames: int, raw_counts: Mapping[str, int]) -> list[str]:
    """Arrays lacking a staged chunk file of the rows to recover (a stream it never made, too)."""
    missing = [k for k, a in table.arrays.items() if not _has_rows(a, start, start + frames)]
    for stream, n in raw_counts.items():
        if not n:
            continue
        if stream not in table.raw_arrays:
            missing.append(f"raw/{stream}")
            continue
        first = table.raw_committed(stream)
        missing += [a.name for a in table.raw_arrays[stream].values() if not _has_rows(a, first, first + n)]
    return missing if missing or table.arrays else ["data (no arrays)"]


def _has_rows(arr: Any, start: int, stop: int) -> bool:
    """Every chunk file holding rows ``[start, stop)`` exists (they are past the published length)."""
    step = arr.chunks[0]
    if not hasattr(arr, "chunk_path"):
        return arr.shape[0] >= stop  # zarr-written arrays grow in place
    return all(arr.chunk_path(c).exists() for c in range(start // step, (stop - 1) // step + 1))
