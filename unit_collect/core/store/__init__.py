"""The episode Zarr store (docs/data-format.md): a diffusion_policy-style replay buffer in zarr format 2.

Public surface::

    from unit_collect.core.store import EpisodeStore, EpisodeMeta

    store = EpisodeStore.create("datasets/allen_key")            # or EpisodeStore.open(path, mode="a")
    with store.begin_episode(EpisodeMeta(object="allen_key")) as ep:
        ep.append({"tactile_image": img, "timestamp": t, "6Dpose": pose, "pose_valid": ok})
    store.n_episodes, store.keys, store.active_episodes(), store.episode_slice(0)
    store.read_frames("tactile_image", [3, 17, 5])              # fast random access for loaders
    store.verify().ok

See :mod:`unit_collect.core.store.store` for the reading API other modules rely on.

The names load on first use (PEP 562): a command that only needs the errors or the lock does not pay for
zarr's import (~0.8 s of every CLI start).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from unit_collect.core.store.codecs import IMAGE_CODECS, JpegCodec
    from unit_collect.core.store.errors import (
        CorruptStoreError,
        DiskFullError,
        EpisodeNotFoundError,
        FrameError,
        IncompatibleStoreError,
        NotAStoreError,
        ReadOnlyStoreError,
        StoreError,
        StoreExistsError,
        StoreLockedError,
        StoreWriteError,
        WriterStateError,
        count_noun,
    )
    from unit_collect.core.store.meta import EpisodeMeta, EpisodeStatus
    from unit_collect.core.store.schema import KeySpec
    from unit_collect.core.store.store import ZARR_NAME, Episode, EpisodeStore
    from unit_collect.core.store.writer import EpisodeWriter

_HOMES = {
    "CorruptStoreError": "errors",
    "DiskFullError": "errors",
    "Episode": "store",
    "EpisodeMeta": "meta",
    "EpisodeNotFoundError": "errors",
    "EpisodeStatus": "meta",
    "EpisodeStore": "store",
    "EpisodeWriter": "writer",
    "FrameError": "errors",
    "IMAGE_CODECS": "codecs",
    "IncompatibleStoreError": "errors",
    "JpegCodec": "codecs",
    "KeySpec": "schema",
    "NotAStoreError": "errors",
    "ReadOnlyStoreError": "errors",
    "StoreError": "errors",
    "StoreExistsError": "errors",
    "StoreLockedError": "errors",
    "StoreWriteError": "errors",
    "WriterStateError": "errors",
    "ZARR_NAME": "store",
    "count_noun": "errors",
}

__all__ = [
    "IMAGE_CODECS",
    "ZARR_NAME",
    "CorruptStoreError",
    "DiskFullError",
    "Episode",
    "EpisodeMeta",
    "EpisodeNotFoundError",
    "EpisodeStatus",
    "EpisodeStore",
    "EpisodeWriter",
    "FrameError",
    "IncompatibleStoreError",
    "JpegCodec",
    "KeySpec",
    "NotAStoreError",
    "ReadOnlyStoreError",
    "StoreError",
    "StoreExistsError",
    "StoreLockedError",
    "StoreWriteError",
    "WriterStateError",
    "count_noun",
]


def __getattr__(name: str) -> object:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value  # later lookups skip this function
    return value
