"""Episodes known only from ``meta/episode_ends`` (stores written by diffusion_policy/UniT code, or
episodes such code appended to one of ours): their synthesised records and content-derived uuids."""

from __future__ import annotations

import hashlib
import logging
import uuid as uuid_lib
from collections.abc import Mapping
from contextlib import suppress
from datetime import datetime, timezone

import numpy as np

from unit_collect.core.store.chunks import ArrayHandle
from unit_collect.core.store.errors import CorruptStoreError
from unit_collect.core.store.layout import FOREIGN_UUID_NAMESPACE
from unit_collect.core.store.meta import EpisodeMeta

logger = logging.getLogger(__name__)

#: Keys with frames up to this size (poses, qpos, actions, timestamps) are hashed whole into plain-store
#: episode uuids; larger ones (images) by their first, middle and last frame (see content_uuids).
FULL_HASH_FRAME_BYTES = 4096
UNKNOWN_CREATED = datetime(1970, 1, 1, tzinfo=timezone.utc)


def check_ends(zarr_ends: np.ndarray, where: str) -> None:
    """:class:`CorruptStoreError` for negative or decreasing episode ends."""
    if len(zarr_ends) and zarr_ends.min() < 0:
        raise CorruptStoreError(f"{where} has negative entries: {zarr_ends[:20]}")
    if len(zarr_ends) and np.any(np.diff(zarr_ends) < 0):
        raise CorruptStoreError(f"{where} is not non-decreasing: {zarr_ends[:20]}")


def foreign_metas(zarr_ends: np.ndarray, first: int) -> list[EpisodeMeta]:
    """Records for episodes ``first..`` of ``episode_ends`` (uuids are filled in later, on first use)."""
    starts = np.concatenate([[0], zarr_ends[:-1]]).astype(np.int64)
    return [
        EpisodeMeta(n_frames=int(zarr_ends[i] - starts[i]), created=UNKNOWN_CREATED)
        for i in range(first, len(zarr_ends))
    ]


def warn_short_arrays(arrays: Mapping[str, ArrayHandle], n_frames: int, zarr_dir: object) -> None:
    """Log arrays shorter than ``episode_ends[-1]`` (their missing rows raise when read)."""
    for arr in arrays.values():
        if arr.shape[0] < n_frames:
            logger.warning(
                "%s/%s has %d rows but meta/episode_ends says %d: reading the missing rows fails",
                zarr_dir,
                arr.name,
                arr.shape[0],
                n_frames,
            )


def content_uuids(
    arrays: Mapping[str, ArrayHandle], starts: np.ndarray, ends: np.ndarray, first: int
) -> list[str]:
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
    for key in sorted(arrays):
        arr = arrays[key]
        head = f"{key}|{np.dtype(arr.dtype).str}|{tuple(arr.frame_shape)}|".encode()
        frame_bytes = int(np.prod(arr.frame_shape, dtype=np.int64)) * np.dtype(arr.dtype).itemsize
        whole = _whole_rows(arr, int(ends[-1])) if frame_bytes <= FULL_HASH_FRAME_BYTES else None
        values = _sample_rows(arr, wanted) if whole is None else {}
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


def _whole_rows(arr: ArrayHandle, n: int) -> np.ndarray | None:
    """Rows ``[0, n)`` of a small array, or None when it is short or a chunk does not decode (the
    uuid then samples rows like a large key's; verify names the damage)."""
    if arr.shape[0] < n:
        return None
    try:
        return arr.read_range(0, n)
    except Exception:  # numcodecs and zarr raise many types for a damaged chunk
        return None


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
