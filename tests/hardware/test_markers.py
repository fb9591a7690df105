"""Marker tracking on simulated frames whose marker shear is known."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.markers import MarkerTracker, draw_markers, marker_grid_px
from hardware.sim import Scenario
from hardware.sim.render import SimRenderer
from hardware.sim.sensor import render_at


def _gel(seed: int = 0) -> np.ndarray:
    """A gel-like background: smooth colour shading and a little noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float32)
    img = np.stack([110 + 0.2 * xx, 140 - 0.1 * yy, 120 + 0.1 * (xx - yy)], axis=-1)
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)


def test_grid_geometry() -> None:
    grid = marker_grid_px()
    assert grid.shape == (7, 9, 2)
    assert np.allclose(grid.reshape(-1, 2).mean(axis=0), [160, 120])
    assert np.allclose(np.diff(grid[0, :, 0]), 32) and np.allclose(np.diff(grid[:, 0, 1]), 32)


def test_tracker_recovers_a_known_shear_field() -> None:
    grid = marker_grid_px()
    rng = np.random.default_rng(3)
    tracker = MarkerTracker()
    assert np.array_equal(tracker.update(draw_markers(_gel(0), grid)), np.zeros((7, 9, 2), np.float32))
    assert tracker.found_fraction == 1.0
    # A smooth shear field (a swirl plus a drift), sub-pixel, up to ~6 px, over a few frames.
    for step in range(1, 4):
        swirl = np.stack([-(grid[..., 1] - 120), grid[..., 0] - 160], axis=-1) * 0.02 * step
        drift = np.array([1.5, -0.7]) * step
        shear = (swirl + drift + rng.normal(0, 0.05, grid.shape)).astype(np.float32)
        measured = tracker.update(draw_markers(_gel(step), grid + shear))
        assert np.abs(measured - shear).max() < 0.35, step
    tracker.reset()
    assert np.abs(tracker.update(draw_markers(_gel(9), grid + shear))).max() == 0.0  # new reference


def test_tracker_on_rendered_contacts_follows_the_simulated_shear() -> None:
    scenario = Scenario("ball", seed=2, motion="slide", start_time=0.0, slide_mm=2.0)
    start, end = scenario.contact_window(0)
    times = np.concatenate([[0.0], np.linspace(start + 0.2, end - 0.2, 5)])  # a no-contact frame first
    images, shear, _ = render_at(scenario, times, SimRenderer(disk_cache=False))
    tracker = MarkerTracker()
    measured = np.stack([tracker.update(img) for img in images])
    assert np.abs(shear).max() > 3.0  # the markers really moved
    err = np.linalg.norm(measured - shear, axis=-1)
    assert np.median(err) < 0.3 and np.percentile(err, 95) < 1.5


def test_bad_image_is_refused() -> None:
    with pytest.raises(ValueError, match="uint8"):
        MarkerTracker().update(np.zeros((240, 320), np.float32))


def test_a_gel_whose_grid_sits_elsewhere_is_still_tracked() -> None:
    # Another spacing, an offset and a slight rotation: the first frame's 63 blobs define the grid.
    nominal = marker_grid_px(spacing_px=28.0) - [160, 120]
    angle = np.deg2rad(2.0)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    grid = (nominal @ rot.T + [171, 113]).astype(np.float32)
    tracker = MarkerTracker()
    tracker.update(draw_markers(_gel(0), grid))
    assert tracker.found_fraction == 1.0 and np.abs(tracker.initial_positions - grid).max() < 0.3
    shear = np.broadcast_to(np.float32([2.0, 1.0]), grid.shape)
    assert np.abs(tracker.update(draw_markers(_gel(1), grid + shear)) - shear).max() < 0.3
