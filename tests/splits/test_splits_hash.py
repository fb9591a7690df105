"""Frame signatures and the near-duplicate search used by the leakage audit."""

from __future__ import annotations

import numpy as np
import pytest

from unit_collect.core.splits import SplitError, frame_signatures, near_duplicates, thumbnails


def _gel_frames(n: int, seed: int) -> np.ndarray:
    """Tactile-like frames: one shared illumination pattern plus a contact blob, each at its own place."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:240, 0:320]
    background = (90 + 60 * np.sin(xx / 40.0) + 40 * np.cos(yy / 30.0))[..., None].repeat(3, axis=2)
    frames = []
    for k in range(n):
        cy, cx = 40 + 160 * ((k * 7) % n) / n, 40 + 240 * ((k * 3) % 11) / 11  # distinct places
        blob = 50 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * 25.0**2))
        noise = rng.normal(0, 2, background.shape)
        frames.append(np.clip(background + blob[..., None] + noise, 0, 255).astype(np.uint8))
    return np.stack(frames)


def _signatures(frames: np.ndarray, background: np.ndarray | None) -> np.ndarray:
    return frame_signatures(thumbnails(frames), background)[0]


def test_noisy_copies_match_and_different_contacts_do_not() -> None:
    frames = _gel_frames(16, seed=0)
    noisy = np.clip(frames + np.random.default_rng(1).normal(0, 4, frames.shape), 0, 255).astype(np.uint8)
    bg = np.median(thumbnails(frames), axis=0)
    i, j, d = near_duplicates(_signatures(frames, bg), _signatures(noisy, bg), threshold=0.25)
    assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == [(k, k) for k in range(16)]
    assert d.max() < 0.15


def test_background_subtraction_is_what_separates_contacts() -> None:
    frames = _gel_frames(16, seed=2)
    raw = _signatures(frames, None)  # without it the shared gel pattern makes every frame look alike
    i, _, _ = near_duplicates(raw, raw, threshold=0.25)
    assert len(i) == 16 * 16
    sub = _signatures(frames, np.median(thumbnails(frames), axis=0))
    i, j, _ = near_duplicates(sub, sub, threshold=0.25)
    assert (i == j).all() and len(i) == 16
    _, contrast = frame_signatures(thumbnails(frames), np.median(thumbnails(frames), axis=0))
    assert (contrast > 1.0).all()


def test_distance_values_and_blocks_match_brute_force() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(300, 768)).astype(np.float32)
    b = np.concatenate([a[:40] + rng.normal(0, 0.1, (40, 768)), 2 * a[40:50], -a[50:60]]).astype(np.float32)
    i, j, d = near_duplicates(a, b, threshold=1.0, block=64)
    brute = np.linalg.norm(a[:, None] - b[None], axis=2) / np.sqrt(
        ((a**2).sum(1)[:, None] + (b**2).sum(1)[None]) / 2
    )
    assert set(zip(i.tolist(), j.tolist(), strict=True)) == set(zip(*np.nonzero(brute <= 1.0), strict=True))
    np.testing.assert_allclose(d, brute[i, j], rtol=1e-4)
    assert set(zip(i.tolist(), j.tolist(), strict=True)) == {(k, k) for k in range(50)}  # scaled x2 ~ 0.63


def test_thumbnail_input_errors_and_grey_images() -> None:
    with pytest.raises(SplitError, match="uint8 images"):
        thumbnails(np.zeros((2, 8, 8, 3), dtype=np.float32))
    assert thumbnails(np.zeros((2, 240, 320), dtype=np.uint8)).shape == (2, 24, 32)
    assert thumbnails(np.zeros((2, 240, 320, 1), dtype=np.uint8)).shape == (2, 24, 32)
