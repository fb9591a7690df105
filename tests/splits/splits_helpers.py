"""Tactile-like test images for the split tests (imported by the tests and conftest)."""

from __future__ import annotations

import numpy as np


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
