"""Helpers of the service tests: a real episode store with short synthetic episodes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unit_collect.core.conventions import POSE3D_KEY, POSE6D_KEY, POSE_VALID_KEY, TACTILE_KEY, TIMESTAMP_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore

N_FRAMES = 12


def make_episode(rng: np.random.Generator, n: int, t0: float) -> dict[str, np.ndarray]:
    """A short episode of random tactile frames and a moving pose (identity-ish rotations)."""
    images = rng.integers(0, 255, size=(n, 240, 320, 3), dtype=np.uint8)
    pose = np.zeros((n, 7), dtype=np.float32)
    pose[:, 0] = np.linspace(0, 0.002, n)
    pose[:, 6] = 1.0
    return {
        TACTILE_KEY: images,
        TIMESTAMP_KEY: t0 + np.arange(n) / 10.0,
        POSE6D_KEY: pose,
        POSE3D_KEY: pose[:, 3:],
        POSE_VALID_KEY: np.ones(n, dtype=bool),
    }


def make_dataset(path: Path, objects: list[str], seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    store = EpisodeStore.create(path)
    with store:
        for i, obj in enumerate(objects):
            store.add_episode(make_episode(rng, N_FRAMES, 1.7e9 + 10 * i), EpisodeMeta(object=obj))
