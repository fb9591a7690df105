"""A small real store whose frames say who they are, for the loader tests."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from loader_helpers import FRAMES, N_EPISODES

from unit_collect.core.store import EpisodeMeta, EpisodeStore


@pytest.fixture(scope="session")
def _pristine_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 episodes x 8 frames. Frame ``g`` (global index) is a constant 60x80 ``cam_wrist`` image with channels
    ``(g, 255 - g, 7)``; ``6Dpose[:, 0] == g``; ``label == g``; ``pose_valid`` is all True."""
    path = tmp_path_factory.mktemp("loader") / "ds"
    with EpisodeStore.create(path, durable=False) as store:
        for e in range(N_EPISODES):
            g = np.arange(e * FRAMES, (e + 1) * FRAMES)
            img = np.empty((FRAMES, 60, 80, 3), dtype=np.uint8)  # small: resizing is tested apart
            img[..., 0] = g[:, None, None]
            img[..., 1] = 255 - g[:, None, None]
            img[..., 2] = 7
            pose = np.zeros((FRAMES, 7), dtype=np.float32)
            pose[:, 0], pose[:, 6] = g, 1.0
            arrays = {
                "cam_wrist": img,
                "6Dpose": pose,
                "label": g.astype(np.int64),
                "pose_valid": np.ones(FRAMES, dtype=bool),
                "timestamp": 1.7e9 + g / 10.0,
            }
            store.add_episode(arrays, EpisodeMeta(object=f"obj{e % 4}"))
    return path


@pytest.fixture
def store_path(_pristine_store: Path, tmp_path: Path) -> Path:
    """A fresh copy of the store above (tests may trim, delete and split it)."""
    return Path(shutil.copytree(_pristine_store, tmp_path / "ds"))
