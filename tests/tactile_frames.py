"""Folders of stored-size tactile frames for the `video:` sensor: a real frame path with no taxim start-up."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from unit_collect.core.conventions import TACTILE_SHAPE


def write_frames(folder: Path, n: int = 10, seed: int = 0) -> Path:
    """``n`` random 240x320 BGR PNGs named ``000.png``... in ``folder`` (made); returns ``folder``."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:03d}.png"), rng.integers(0, 255, TACTILE_SHAPE, dtype=np.uint8))
    return folder
