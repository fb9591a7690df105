"""The read half of the array table: episode ids, ranges, frame and raw reads, completeness.

:class:`TableReads` is a base of :class:`~unit_collect.core.store.table.ArrayTable`; it reads the
table's public state (``metas``, ``ends``, ``arrays``, ``raw_arrays``) and never writes.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from unit_collect.core.store.chunks import ArrayHandle
from unit_collect.core.store.errors import CorruptStoreError, EpisodeNotFoundError, count_noun
from unit_collect.core.store.meta import EpisodeMeta

EpisodeId = int | str


class TableReads:
    """Reads of committed episodes: every index is checked against the committed frames, and rows an
    array does not have are an error, never made-up values."""

    zarr_dir: Path
    ends: np.ndarray
    arrays: dict[str, ArrayHandle]
    raw_arrays: dict[str, dict[str, ArrayHandle]]

    @property
    def metas(self) -> list[EpisodeMeta]:
        raise NotImplementedError

    @property
    def meta_list(self) -> list[EpisodeMeta]:
        raise NotImplementedError

    @property
    def n_episodes(self) -> int:
        return len(self.meta_list)

    @property
    def n_frames(self) -> int:
        return int(self.ends[-1]) if len(self.ends) else 0

    @property
    def keys(self) -> list[str]:
        return sorted(self.arrays)

    @property
    def raw_streams(self) -> list[str]:
        return sorted(self.raw_arrays)

    def raw_counts(self, stream: str, metas: Sequence[EpisodeMeta] | None = None) -> list[int]:
        """Samples of ``stream`` per episode."""
        return [m.raw_samples.get(stream, 0) for m in (self.metas if metas is None else metas)]

    def raw_committed(self, stream: str) -> int:
        return int(sum(self.raw_counts(stream)))

    def array(self, key: str) -> ArrayHandle:
        try:
            return self.arrays[key]
        except KeyError:
            raise KeyError(
                f"no key {key!r} in {self.zarr_dir} (keys: {', '.join(self.keys) or 'none'})"
            ) from None

    def index(self, episode: EpisodeId) -> int:
        """Episode index from an index (``0 <= i < n_episodes``; negative ones are refused, so a stray
        ``-1`` never edits the last episode) or a uuid."""
        if isinstance(episode, str):
            for i, m in enumerate(self.metas):
                if m.uuid == episode:
                    return i
            raise EpisodeNotFoundError(f"no episode with uuid {episode!r} in {self.zarr_dir}")
        if isinstance(episode, (bool, np.bool_)) or not isinstance(episode, (int, np.integer)):
            raise TypeError(f"episode must be an index or a uuid string, got {episode!r}")
        i = int(episode)
        counted = count_noun(self.n_episodes, "episode")
        if i < 0:
            raise EpisodeNotFoundError(
                f"episode {i}: negative indexes are refused; {self.zarr_dir} has {counted}, indexed from 0"
            )
        if i >= self.n_episodes:
            raise EpisodeNotFoundError(f"episode {i} out of range: {self.zarr_dir} has {counted}")
        return i

    def indices(self, episodes: EpisodeId | Iterable[EpisodeId]) -> list[int]:
        if isinstance(episodes, (str, int, np.integer)):
            episodes = [episodes]
        return [self.index(e) for e in episodes]

    def episode_range(self, episode: EpisodeId) -> slice:
        i = self.index(episode)
        return slice(int(self.ends[i - 1]) if i > 0 else 0, int(self.ends[i]))

    def episode_slice(self, episode: EpisodeId) -> slice:
        i = self.index(episode)
        full = self.episode_range(i)
        trim = self._meta_list[i].trim  # no uuid needed: frame reads stay free of the uuid derivation
        if trim is None:
            return full
        return slice(full.start + trim[0], full.start + min(trim[1], full.stop - full.start))

    def require_rows(self, arr: ArrayHandle, rows: int, committed: int, unit: str = "rows") -> None:
        """Refuse to read rows an array does not have (chunk padding would read as made-up values)."""
        if arr.shape[0] < rows:
            raise CorruptStoreError(
                f"{self.zarr_dir}/{arr.name} has {arr.shape[0]} {unit} but meta/episode_ends says "
                f"{committed}: frames {arr.shape[0]}..{committed - 1} are missing "
                "(run `unit-collect store verify`)"
                if unit == "rows"
                else f"{self.zarr_dir}/{arr.name} has {arr.shape[0]} {unit} but the episode records say "
                f"{committed}: samples {arr.shape[0]}.. are missing"
            )

    def read_frames(
        self, key: str, indices: Sequence[int] | np.ndarray, out: np.ndarray | None
    ) -> np.ndarray:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= self.n_frames):
            raise IndexError(
                f"frame indices must lie in [0, {self.n_frames}) for {key!r}, got {idx.min()}..{idx.max()}"
            )
        arr = self.array(key)
        if len(idx):
            self.require_rows(arr, int(idx.max()) + 1, self.n_frames)
        return arr.read_rows(idx, out=out)

    def read_range(self, key: str, start: int, stop: int) -> np.ndarray:
        if not 0 <= start <= stop <= self.n_frames:
            raise IndexError(
                f"range [{start}, {stop}) outside the {self.n_frames} committed frames of {key!r}"
            )
        arr = self.array(key)
        if stop > start:
            self.require_rows(arr, stop, self.n_frames)
        return arr.read_range(start, stop)

    def raw(self, stream: str, episode: EpisodeId) -> dict[str, np.ndarray]:
        if stream not in self.raw_arrays:
            raise KeyError(
                f"no raw stream {stream!r} in {self.zarr_dir} "
                f"(streams: {', '.join(self.raw_streams) or 'none'})"
            )
        i = self.index(episode)
        counts = self.raw_counts(stream)
        stop = int(sum(counts[: i + 1]))
        start = stop - counts[i]
        for arr in self.raw_arrays[stream].values():
            if stop > start:
                self.require_rows(arr, stop, self.raw_committed(stream), unit="samples")
        return {name: arr.read_range(start, stop) for name, arr in self.raw_arrays[stream].items()}

    def check_complete(self) -> None:
        """:class:`CorruptStoreError` naming every array holding fewer rows than the records claim."""
        short = [
            f"{arr.name} has {arr.shape[0]} rows, meta/episode_ends says {self.n_frames}"
            for arr in (self.arrays[k] for k in self.keys)
            if arr.shape[0] < self.n_frames
        ]
        for stream in self.raw_streams:
            need = self.raw_committed(stream)
            short += [
                f"{arr.name} has {arr.shape[0]} samples, the episode records say {need}"
                for arr in self.raw_arrays[stream].values()
                if arr.shape[0] < need
            ]
        if short:
            raise CorruptStoreError(f"{self.zarr_dir} is missing committed frames: {'; '.join(short)}")
