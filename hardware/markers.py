"""The gel's 7x9 marker grid: where the markers sit, and a tracker that measures their shear.

Shear is ``(7, 9, 2)`` float32: for each marker (row, column), its current minus its initial position
``(dx, dy)`` in pixels of the 240x320 image (``x`` along columns, ``y`` along rows). The simulated Mini
draws its markers at :func:`marker_grid_px` plus the contact's shear, so the tracker can be checked
against a known answer.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from unit_collect.core.conventions import MARKER_GRID, TACTILE_HEIGHT, TACTILE_WIDTH

log = logging.getLogger(__name__)

MARKER_SPACING_PX = 32.0  # at 240x320: 9 columns x 7 rows cover the cropped gel
MARKER_RADIUS_PX = 3.5


def marker_grid_px(
    height: int = TACTILE_HEIGHT, width: int = TACTILE_WIDTH, spacing_px: float = MARKER_SPACING_PX
) -> np.ndarray:
    """Rest positions ``(7, 9, 2)`` ``(x, y)`` of the markers, centred on a ``height`` x ``width`` image."""
    rows, cols = MARKER_GRID
    scale = width / TACTILE_WIDTH
    xs = width / 2 + (np.arange(cols) - (cols - 1) / 2) * spacing_px * scale
    ys = height / 2 + (np.arange(rows) - (rows - 1) / 2) * spacing_px * scale
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], axis=-1).astype(np.float32)


def draw_markers(
    image: np.ndarray, positions_px: np.ndarray, radius_px: float = MARKER_RADIUS_PX, darkness: float = 0.8
) -> np.ndarray:
    """Darken soft discs at ``positions_px`` (``(..., 2)`` ``(x, y)``) on a uint8 BGR image (in place)."""
    h, w = image.shape[:2]
    reach = int(np.ceil(radius_px + 1.5))
    offsets = np.arange(-reach, reach + 1)
    for x, y in positions_px.reshape(-1, 2):
        cx, cy = round(x), round(y)
        x0, x1 = max(cx - reach, 0), min(cx + reach + 1, w)
        y0, y1 = max(cy - reach, 0), min(cy + reach + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        dx = offsets[x0 - cx + reach : x1 - cx + reach] + cx - x
        dy = offsets[y0 - cy + reach : y1 - cy + reach] + cy - y
        dist = np.hypot(dx[None, :], dy[:, None])
        # Anti-aliased edge: sub-pixel positions move the blob's centroid (the tracker sees it).
        alpha = np.clip(radius_px + 0.5 - dist, 0.0, 1.0) * darkness
        patch = image[y0:y1, x0:x1].astype(np.float32)
        image[y0:y1, x0:x1] = (patch * (1.0 - alpha[..., None]) + 0.5).astype(np.uint8)
    return image


class MarkerTracker:
    """Tracks the 7x9 markers from frame to frame and reports their shear against the first frame.

    Dark blobs are found against the local background (the gel's shading varies slowly, markers are
    small and dark). In the first frame, 63 blobs are sorted into 7 rows of 9 (so a gel whose grid sits
    a little differently still works); otherwise they are matched to the nominal grid. Later, each
    marker moves to the nearest blob within ``max_step_px`` of its previous position; a marker that is
    not found keeps its last position.
    """

    def __init__(
        self,
        *,
        spacing_px: float = MARKER_SPACING_PX,
        min_area_px: int = 6,
        max_area_px: int = 400,
        contrast: float = 18.0,
        max_step_px: float | None = None,
    ) -> None:
        self.spacing_px = spacing_px
        self.min_area_px = min_area_px
        self.max_area_px = max_area_px
        self.contrast = contrast
        self.max_step_px = max_step_px if max_step_px is not None else 0.45 * spacing_px
        self._initial: np.ndarray | None = None
        self._current: np.ndarray | None = None
        self.found_fraction = 0.0  # share of markers found in the last frame

    @property
    def initial_positions(self) -> np.ndarray | None:
        """The ``(7, 9, 2)`` reference positions (from the first frame), or ``None`` before it."""
        return self._initial

    def reset(self) -> None:
        """Forget the reference: the next frame becomes the new zero-shear frame."""
        self._initial = None
        self._current = None

    def detect(self, image: np.ndarray) -> np.ndarray:
        """Centroids ``(K, 2)`` ``(x, y)`` of the dark blobs in a BGR uint8 image."""
        if image.ndim != 3 or image.dtype != np.uint8:
            raise ValueError(f"MarkerTracker: expected an HxWx3 uint8 image, got {image.shape} {image.dtype}")
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
        background = cv2.GaussianBlur(gray, (0, 0), sigmaX=self.spacing_px / 4)
        darkness = np.clip(background - gray, 0.0, None)  # markers are darker than their surroundings
        mask = (darkness > self.contrast).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return np.zeros((0, 2), np.float32)
        area = stats[1:, cv2.CC_STAT_AREA]
        keep = np.flatnonzero((area >= self.min_area_px) & (area <= self.max_area_px)) + 1
        ys, xs = np.nonzero(labels)
        lab = labels[ys, xs]
        weight = darkness[ys, xs]
        sums = np.zeros((n, 3), np.float64)
        np.add.at(sums, lab, np.stack([weight * xs, weight * ys, weight], axis=-1))
        sums = sums[keep]
        return (sums[:, :2] / sums[:, 2:3]).astype(np.float32)

    def update(self, image: np.ndarray) -> np.ndarray:
        """Shear ``(7, 9, 2)`` float32 of ``image`` against the first frame seen (zeros for that frame)."""
        blobs = self.detect(image)
        if self._current is None:
            h, w = image.shape[:2]
            guess = self._grid_from_blobs(blobs)
            if guess is None:  # not exactly 7x9 blobs: start from the nominal grid
                guess = marker_grid_px(h, w, self.spacing_px * TACTILE_WIDTH / w)
            matched, found = self._match(guess, blobs, self.spacing_px * 0.5)
            self._initial = matched
            self._current = matched.copy()
            self.found_fraction = float(found.mean())
            if self.found_fraction < 0.5:
                log.warning(
                    "marker tracker: only %.0f %% of the 7x9 markers found", 100 * self.found_fraction
                )
            return np.zeros((*MARKER_GRID, 2), np.float32)
        matched, found = self._match(self._current, blobs, self.max_step_px)
        self._current = matched
        self.found_fraction = float(found.mean())
        return (matched - self.initial_positions).astype(np.float32)

    @staticmethod
    def _grid_from_blobs(blobs: np.ndarray) -> np.ndarray | None:
        """Exactly 63 blobs sorted into 7 rows of 9 (any spacing, offset or small rotation), else None."""
        rows, cols = MARKER_GRID
        if len(blobs) != rows * cols:
            return None
        by_y = blobs[np.argsort(blobs[:, 1])].reshape(rows, cols, 2)
        grid = np.stack([row[np.argsort(row[:, 0])] for row in by_y])
        # Accept only a grid whose rows really are rows: each row's spread in y below the row spacing.
        row_gap = np.diff(grid[..., 1].mean(axis=1)).min()
        if row_gap <= 0 or np.ptp(grid[..., 1], axis=1).max() > 0.5 * row_gap:
            return None
        return grid.astype(np.float32)

    @staticmethod
    def _match(previous: np.ndarray, blobs: np.ndarray, max_dist: float) -> tuple[np.ndarray, np.ndarray]:
        """Each previous marker moves to its nearest blob within ``max_dist`` (one blob per marker)."""
        prev = previous.reshape(-1, 2)
        out = prev.copy()
        found = np.zeros(len(prev), bool)
        if len(blobs):
            d = np.linalg.norm(prev[:, None, :] - blobs[None, :, :], axis=-1)  # (63, K)
            taken = np.zeros(len(blobs), bool)
            for i in np.argsort(d.min(axis=1)):  # closest pairs first
                order = np.argsort(d[i])
                for j in order:
                    if d[i, j] > max_dist:
                        break
                    if not taken[j]:
                        taken[j] = True
                        out[i] = blobs[j]
                        found[i] = True
                        break
        return out.reshape(previous.shape).astype(np.float32), found.reshape(previous.shape[:-1])
