"""Contact from the images alone, for recorded stores (the simulator writes its truth as ``contact``).

A frame is in contact when at least ``min_pixels`` pixels (counted at 240x320; scaled for other sizes)
differ from the episode's **no-contact reference frame** by more than ``threshold`` grey levels in
their largest channel. The reference is the episode's first stored frame: record each episode starting
with the gel untouched; a store whose episodes begin in contact needs its ``contact`` key written
another way.

Defaults, from the simulated sensor (docs/science.md): the lightest press the scenarios make (0.3 mm
of the ball) changes ~60 grey levels over ~7 mm^2 (hundreds of pixels), resampling noise stays below 8;
a real GelSight Mini's sensor noise is a few grey levels. ``threshold=8``, ``min_pixels=20``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unit_collect.core import conventions as cv
from unit_collect.core.store import EpisodeStore

THRESHOLD = 8  # grey levels, max over channels
MIN_PIXELS = 20  # at 240x320


def detect_contact(
    images: np.ndarray, reference: np.ndarray, *, threshold: int = THRESHOLD, min_pixels: int = MIN_PIXELS
) -> np.ndarray:
    """(N,) bool: which uint8 ``(N, H, W, C)`` frames differ from ``reference`` ``(H, W, C)`` by more than
    ``threshold`` on at least ``min_pixels`` pixels (scaled from 240x320 to the frames' size)."""
    if images.shape[1:] != reference.shape:
        raise ValueError(f"frames {images.shape[1:]} and reference {reference.shape} differ in shape")
    h, w = images.shape[1:3]
    need = max(1, round(min_pixels * h * w / (cv.TACTILE_HEIGHT * cv.TACTILE_WIDTH)))
    diff = np.abs(images.astype(np.int16) - reference[None].astype(np.int16))
    changed = (diff.max(-1) if diff.ndim == 4 else diff) > threshold
    return changed.reshape(len(images), -1).sum(1) >= need


def detect_store_contact(
    dataset: Path, *, key: str = cv.TACTILE_KEY, threshold: int = THRESHOLD, min_pixels: int = MIN_PIXELS
) -> np.ndarray:
    """(n_frames,) bool over the whole store: :func:`detect_contact` per episode against its first
    frame (False for the reference frame itself and for frames of inactive episodes)."""
    store = EpisodeStore.open(dataset, mode="r")
    try:
        out = np.zeros(store.n_frames, dtype=bool)
        for ep in store.active_episodes():
            rows = store.episode_range(int(ep))
            if rows.stop - rows.start < 2:
                continue
            images = np.asarray(store.read_range(key, rows.start, rows.stop))
            out[rows.start : rows.stop] = detect_contact(
                images, images[0], threshold=threshold, min_pixels=min_pixels
            )
        return out
    finally:
        store.close()
