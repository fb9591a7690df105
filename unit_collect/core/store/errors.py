"""Errors raised by the episode store. Each message says what went wrong, where, and what to try next."""

from __future__ import annotations


class StoreError(RuntimeError):
    """Base class of every store error."""


class NotAStoreError(StoreError, FileNotFoundError):
    """The path is not an episode store (no ``replay_buffer.zarr`` holding ``meta/episode_ends``)."""


class StoreExistsError(StoreError, FileExistsError):
    """``EpisodeStore.create`` found a store already there (pass ``exist_ok=True`` or use ``open``)."""


class ReadOnlyStoreError(StoreError, PermissionError):
    """A write was attempted on a store opened with ``mode="r"``."""


class StoreLockedError(StoreError):
    """Another writer holds the store's lock; the message names the holder (pid, host, since)."""


class FrameError(StoreError, ValueError):
    """A frame or episode array has the wrong key set, shape or dtype (message names key and frame)."""


class EpisodeNotFoundError(StoreError, IndexError):
    """An episode index or uuid does not exist in the store."""


class WriterStateError(StoreError):
    """An episode writer was used after it was committed or aborted."""


class StoreWriteError(StoreError, OSError):
    """Writing to disk failed; the episode in progress was not committed, committed episodes are intact.

    ``errno`` is the operating system's error number (e.g. ``errno.ENOSPC``), ``str(exc)`` the message.
    """

    def __init__(self, error_number: int, message: str):
        super().__init__(message)
        self.errno = error_number
        self.strerror = message

    def __str__(self) -> str:
        return self.strerror


class DiskFullError(StoreWriteError):
    """The disk filled up (ENOSPC) while writing; committed episodes are intact."""


class CorruptStoreError(StoreError):
    """The store's files are inconsistent or a chunk cannot be decoded (message names array and chunk)."""


class IncompatibleStoreError(StoreError, ValueError):
    """Two stores (merge) or an episode and a store disagree on keys, shapes or dtypes."""


def count_noun(n: int, noun: str) -> str:
    """``"1 episode"``, ``"3 episodes"``: counts in messages and CLI output."""
    return f"{n} {noun}{'' if n == 1 else 's'}"
