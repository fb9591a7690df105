"""Small real stores for the split tests, written through EpisodeStore into tmp_path."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from unit_collect.store import EpisodeMeta, EpisodeStore


def gel_frames(n: int, seed: int, *, contact: bool = True) -> np.ndarray:
    """``(n, 240, 320, 3)`` tactile-like frames: a shared gel pattern plus (``contact``) a moving blob."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:240, 0:320]
    background = 90 + 60 * np.sin(xx / 40.0) + 40 * np.cos(yy / 30.0)
    cy, cx = rng.uniform(60, 180), rng.uniform(60, 260)
    frames = np.empty((n, 240, 320, 3), dtype=np.uint8)
    for k in range(n):
        blob = 60 * contact * np.exp(-((yy - cy - 4 * k) ** 2 + (xx - cx) ** 2) / (2 * 22.0**2))
        img = background + blob + rng.normal(0, 1.5, background.shape)
        frames[k] = np.clip(img, 0, 255).astype(np.uint8)[..., None]
    return frames


@pytest.fixture
def make_store(tmp_path: Path) -> Callable[..., Path]:
    """``make_store(n_episodes, frames=6, objects=None, sessions=None, images=None)`` -> dataset dir.

    ``images[i]`` (``(frames, 240, 320, 3)`` uint8) replaces episode ``i``'s default blank frames.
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
                if img is None:
                    img = np.full((frames, 240, 320, 3), 100, dtype=np.uint8)
                pose = np.zeros((len(img), 7), dtype=np.float32)
                pose[:, 6] = 1.0
                meta = EpisodeMeta(
                    object=objects[i] if objects else "allen_key",
                    session=sessions[i] if sessions else None,
                    extra={"surface": f"s{i % 2}"},
                )
                store.add_episode({"tactile_image": img, "6Dpose": pose}, meta)
        return path

    return make
