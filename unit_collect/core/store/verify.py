"""``store.verify()``: every inconsistency of a store, each naming its array, chunk file or episode.

Severities: ``error`` (committed data is missing, damaged or contradictory), ``warning`` (leftovers
that the next ``open(mode="a")`` repairs, or files other tools changed), ``info`` (a write in flight by
a live process: not an inconsistency). :attr:`VerifyReport.exit_code` is what ``unit-collect store
verify`` exits with: 0 clean (infos allowed), 1 any error, 3 warnings only.
"""

from __future__ import annotations

import json
import math
import os
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from unit_collect.core.store.chunks import PARTIAL_SUFFIX, ArrayHandle, ChunkArray, chunk_index
from unit_collect.core.store.errors import CorruptStoreError, count_noun
from unit_collect.core.store.lock import LOCK_NAME
from unit_collect.core.store.table import ArrayTable

Severity = Literal["error", "warning", "info"]
EXIT_CLEAN, EXIT_ERRORS, EXIT_WARNINGS = 0, 1, 3


class Problem(BaseModel):
    """One finding of :func:`verify_store`."""

    severity: Severity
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

    @property
    def warnings(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "warning"]

    @property
    def clean(self) -> bool:
        """No error and no warning (a write in flight, reported as info, is allowed)."""
        return not self.errors and not self.warnings

    @property
    def exit_code(self) -> int:
        """0 clean, 1 any error, 3 warnings only (what ``unit-collect store verify`` exits with)."""
        return EXIT_ERRORS if self.errors else EXIT_WARNINGS if self.warnings else EXIT_CLEAN

    def summary(self) -> str:
        """Human-readable lines for the CLI."""
        if self.errors:
            head = f"{len(self.errors)} ERROR(S)"
        elif self.warnings:
            head = f"{len(self.warnings)} WARNING(S)"
        else:
            head = "OK"
        lines = [
            f"{head}: {self.path}: {count_noun(self.n_episodes, 'episode')}, "
            f"{count_noun(self.n_frames, 'frame')}, "
            f"{count_noun(self.chunks_checked, 'chunk')} "
            f"{'decoded' if self.decoded else 'present (quick: not decoded)'}"
        ]
        lines += [f"  {p.severity}: {p.where}: {p.message}" for p in self.problems]
        return "\n".join(lines)


def _check_array(
    arr: ArrayHandle, n: int, decode: bool, strict: bool, problems: list[Problem]
) -> tuple[int, int]:
    """Length, presence of every committed chunk file and (with ``decode``) its contents, of one array;
    returns ``(chunks checked, chunk files past the committed rows)``."""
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
                message=f"has {arr.shape[0] - n} uncommitted rows past {n} (written by another tool, or an "
                "older version's crash: the next open with mode='a' repairs it)",
            )
        )
    step = arr.chunks[0]
    n_chunks = math.ceil(n / step)
    if not isinstance(arr, ChunkArray):  # not plain zarr 2 time chunks: let zarr decode block by block
        if not decode:
            return 0, 0
        for c in range(n_chunks):
            try:
                arr.read_range(c * step, min(n, (c + 1) * step))
            except Exception as exc:
                problems.append(
                    Problem(severity="error", where=f"{name} rows {c * step}..", message=str(exc))
                )
        return n_chunks, 0
    names = os.listdir(arr.array_dir) if arr.array_dir.is_dir() else []  # one listing, not a stat per chunk
    present = set(names)
    staged = sum(1 for f in names if (c := chunk_index(f)) is not None and c >= n_chunks)
    checked = 0
    for c in range(n_chunks):
        key = arr.chunk_key(c)
        if key not in present:
            # We write every chunk; other writers may skip chunks equal to the fill value.
            first, last = c * step, min(n, (c + 1) * step) - 1
            problems.append(
                Problem(
                    severity="error" if strict else "warning",
                    where=f"{name}/{key}",
                    message=f"chunk file is missing: frames {first}..{last} "
                    + ("cannot be read" if strict else f"read as fill value {arr.fill_value}"),
                )
            )
            continue
        checked += 1
        if decode:
            try:
                arr.decode_chunk(c)
            except CorruptStoreError as exc:
                problems.append(Problem(severity="error", where=f"{name}/{key}", message=str(exc)))
    return checked, staged


def _writer_alive(table: ArrayTable) -> bool:
    """True when the writer lock's holder is a live process on this host (its write is in flight)."""
    try:
        info = json.loads((table.dataset_dir / LOCK_NAME).read_text() or "{}")
        os.kill(int(info["pid"]), 0)
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return info.get("host") == os.uname().nodename


def verify_store(table: ArrayTable, *, decode: bool = True) -> VerifyReport:
    """Check episode ends, array lengths, metadata, links and (with ``decode``) every committed chunk."""
    problems: list[Problem] = []
    n = table.n_frames
    ends = table.ends
    if not np.array_equal(table.zarr_ends, ends):
        problems.append(
            Problem(
                severity="warning",
                where="meta/episode_ends",
                message=f"{len(table.zarr_ends)} entries differ from the {len(ends)} committed episode "
                "records "
                "(an older version's interrupted commit: the next open with mode='a' rewrites it)",
            )
        )
    if len(ends) and ends.min() < 0:
        problems.append(Problem(severity="error", where="meta/episode_ends", message="ends are negative"))
    elif len(ends) and np.any(np.diff(ends) < 0):
        problems.append(
            Problem(severity="error", where="meta/episode_ends", message="ends are not non-decreasing")
        )
    if not table.keys and n:
        problems.append(
            Problem(severity="error", where="data", message=f"no arrays but {n} committed frames")
        )
    chunks = staged = 0
    for key in table.keys:
        c, s = _check_array(table.arrays[key], n, decode, table.strict, problems)
        chunks, staged = chunks + c, staged + s
    metas = table.metas
    uuids = [m.uuid for m in metas]
    dups = sorted({u for u in uuids if uuids.count(u) > 1})
    if dups:
        problems.append(
            Problem(severity="error", where=".zattrs episodes", message=f"duplicate uuids {dups}")
        )
    for i, meta in enumerate(metas):
        if meta.trim is not None and meta.trim[1] > (meta.n_frames or 0):
            problems.append(
                Problem(severity="error", where=f"episode {i}", message=f"trim {meta.trim} past its end")
            )
    for stream in table.raw_streams:
        for arr in table.raw_arrays[stream].values():
            c, s = _check_array(arr, table.raw_committed(stream), decode, table.strict, problems)
            chunks, staged = chunks + c, staged + s
        rarr = table.ends_array(stream)
        rends = np.asarray(rarr.read_range(0, rarr.shape[0]), dtype=np.int64)
        if not np.array_equal(rends, np.cumsum(table.raw_counts(stream)).astype(np.int64)):
            problems.append(
                Problem(
                    severity="warning",
                    where=f"raw/{stream}/meta/episode_ends",
                    message="differs from the records",
                )
            )
    in_flight = table.writing_path.exists()
    alive = in_flight and _writer_alive(table)
    if in_flight:
        try:
            pid = json.loads(table.writing_path.read_text()).get("pid")
        except ValueError:
            pid = None
        problems.append(
            Problem(
                severity="info" if alive else "warning",
                where=str(table.writing_path),
                message=f"a write by pid {pid} is in flight (peers see the committed episodes only)"
                if alive
                else f"a write by pid {pid} was interrupted (the next open with mode='a' recovers it)",
            )
        )
    if staged:
        problems.append(
            Problem(
                severity="info" if alive else "warning",
                where=str(table.zarr_dir),
                message=f"{count_noun(staged, 'chunk file')} past the committed rows: staged by the write in "
                "flight"
                if alive
                else f"{count_noun(staged, 'chunk file')} past the committed rows, left by an "
                "interrupted write (the next open with mode='a' recovers or deletes them)",
            )
        )
    if table.publisher.is_linked():
        taken = [rel for rel in table.published_names() if not table.publisher.all_linked([rel])]
        if taken:
            problems.append(
                Problem(
                    severity="warning",
                    where=taken[0],
                    message=f"{count_noun(len(taken), 'published file')} written in place of the store's "
                    "links "
                    f"by another tool ({', '.join(taken[:3])}): the next open with mode='a' takes them over",
                )
            )
    partial = sum(
        1
        for _d, dirs, files in os.walk(table.zarr_dir)
        for f in [*dirs, *files]
        if f.endswith(PARTIAL_SUFFIX)
    )
    if partial and not alive:
        problems.append(
            Problem(
                severity="warning",
                where=str(table.zarr_dir),
                message=f"{partial} temporary files from interrupted writes",
            )
        )
    return VerifyReport(
        path=str(table.zarr_dir),
        ok=not any(p.severity == "error" for p in problems),
        n_episodes=table.n_episodes,
        n_frames=n,
        chunks_checked=chunks,
        decoded=decode,
        problems=problems,
    )
