"""Fixtures for the store tests: real stores on disk with small, deterministic episodes."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from store_helpers import episode_arrays

from unit_collect.core.store import EpisodeMeta, EpisodeStore


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return tmp_path / "dataset"


@pytest.fixture
def filled(dataset: Path) -> Callable[..., EpisodeStore]:
    """Factory: a writable store with episodes of the given lengths (episode numbers 0, 1, ...)."""

    def make(*lengths: int, durable: bool = False) -> EpisodeStore:
        store = EpisodeStore.create(dataset, durable=durable)
        for e, n in enumerate(lengths):
            store.add_episode(episode_arrays(e, n), EpisodeMeta(object=f"obj{e % 2}", extra={"episode": e}))
        return store

    return make
