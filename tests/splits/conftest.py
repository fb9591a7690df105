"""Small real stores for the split tests, written through EpisodeStore into tmp_path."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from unit_collect.core.store import EpisodeMeta, EpisodeStore


@pytest.fixture
def make_store(tmp_path: Path) -> Callable[..., Path]:
    """``make_store(n_episodes, frames=6, objects=None, sessions=None, images=None)`` -> dataset dir.

    With ``images`` (episode -> ``(frames, 240, 320, 3)`` uint8, for every episode) the store has
    ``tactile_image``; without, only ``6Dpose`` (splitting never reads pixels).
    """
    counter = iter(range(1000))

    def make(
        n_episodes: int,
        frames: int = 6,
        *,
        objects: Sequence[str] | None = None,
        sessions: Sequence[str] | None = None,
        images: dict[int, np.ndarray] | None = None,
    ) -> Path:
        path = tmp_path / f"ds{next(counter)}"
        with EpisodeStore.create(path, durable=False) as store:
            for i in range(n_episodes):
                img = (images or {}).get(i)
                n = frames if img is None else len(img)
                pose = np.zeros((n, 7), dtype=np.float32)
                pose[:, 6] = 1.0
                meta = EpisodeMeta(
                    object=objects[i] if objects else "allen_key",
                    session=sessions[i] if sessions else None,
                    extra={"surface": f"s{i % 2}"},
                )
                arrays = {"6Dpose": pose} if img is None else {"tactile_image": img, "6Dpose": pose}
                store.add_episode(arrays, meta)
        return path

    return make
