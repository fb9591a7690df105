"""The simulated object library: procedural height maps of the objects pressed on the simulated Mini.

Each object is a height map of its LOWER surface (the side that meets the gel) in its own frame, in mm:
``height[row, col]`` is how far the surface lies above the object's tip plane ``z = 0`` at
``x = (col - cx) * pixel_mm``, ``y = (row - cy) * pixel_mm`` (``NO_SURFACE`` where the object has no
surface). The object frame's origin is its tip (the point that touches first when it is held level),
``+z`` points away from the gel, ``x``/``y`` follow the sensor image's columns/rows when the object is
held with the identity rotation. Maps are rasterised at the GelSight Mini calibration's 0.0295 mm/px so
that a full-resolution render needs no resampling.

Objects (label = index in :data:`OBJECT_NAMES`): ``ball`` (8 mm bead), ``allen_key`` (2.5 mm hex L-key),
``usb_plug`` (USB-A shell with its two latch windows and the plastic body), ``nut`` (M5 hex nut),
``screw`` (M3 screw lying on its side, touching at the head and the thread tip), ``strawberry``
(artificial strawberry with seed pits).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)

PIXEL_MM = 0.0295  # taxim's GelSight Mini calibration, mm per pixel at 480x640
NO_SURFACE = 50.0  # mm: "no object here" (far above the gel, never in contact)
MAP_SIZE_MM = 32.0  # square extent of every map; the sensor sees 18.9 x 14.2 mm

OBJECT_NAMES: tuple[str, ...] = ("ball", "allen_key", "usb_plug", "nut", "screw", "strawberry")


class UnknownObject(KeyError):
    """The object name is not in the library (the message lists the names)."""

    def __str__(self) -> str:  # KeyError quotes its message; show it plainly
        return str(self.args[0])


@dataclass(frozen=True, eq=False)
class TactileObject:
    """One object of the library: a height map of its lower surface and how it rolls."""

    name: str
    label: int
    description: str
    height_mm: np.ndarray  # (H, W) float32, mm above the tip plane; NO_SURFACE outside the object
    pixel_mm: float
    roll_radius_mm: float  # radius the object rolls or rocks about (its centre of rotation above the tip)

    def sample(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Height (mm) of the lower surface at object-frame points ``x_mm``, ``y_mm`` (bilinear)."""
        h, w = self.height_mm.shape
        map_x = (np.asarray(x_mm, np.float32) / self.pixel_mm + (w - 1) / 2).astype(np.float32)
        map_y = (np.asarray(y_mm, np.float32) / self.pixel_mm + (h - 1) / 2).astype(np.float32)
        return cv2.remap(
            self.height_mm,
            map_x,
            map_y,
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=NO_SURFACE,
        )

    @functools.cached_property
    def surface_points_mm(self) -> np.ndarray:
        """``(P, 3)`` points (mm, object frame) of the part of the surface near the tip plane (subsampled)."""
        h, w = self.height_mm.shape
        step = max(1, round(0.25 / self.pixel_mm))  # one point per 0.25 mm
        rows, cols = np.mgrid[0:h:step, 0:w:step]
        z = self.height_mm[rows, cols]
        keep = z < 3.0  # only the part that can come near the gel under small tilts
        x = (cols[keep] - (w - 1) / 2) * self.pixel_mm
        y = (rows[keep] - (h - 1) / 2) * self.pixel_mm
        return np.stack([x, y, z[keep]], axis=-1).astype(np.float64)


def _grid(pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    n = round(MAP_SIZE_MM / pixel_mm) | 1  # odd, so the origin is a pixel centre
    c = (np.arange(n) - (n - 1) / 2) * pixel_mm
    return np.meshgrid(c, c, indexing="xy")  # x along columns, y along rows


def _cap(rho: np.ndarray, radius: float) -> np.ndarray:
    """Height of a sphere/cylinder of ``radius`` above its lowest line at distance ``rho`` from it."""
    inside = rho < radius
    out = np.full(rho.shape, NO_SURFACE)
    out[inside] = radius - np.sqrt(radius**2 - rho[inside] ** 2)
    return out


def _ball(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return _cap(np.hypot(x, y), 4.0)


def _hex_profile(d: np.ndarray, across_flats: float) -> np.ndarray:
    """Hex bar lying on a flat face: height above the face at distance ``d`` from the bar's axis line."""
    side = across_flats / np.sqrt(3.0)
    out = np.full(d.shape, NO_SURFACE)
    flat = d <= side / 2
    slope = (d > side / 2) & (d <= side)
    out[flat] = 0.0
    out[slope] = (d[slope] - side / 2) * np.sqrt(3.0)
    return out


def _allen_key(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    corner_x, short_len, bend_r = 4.0, 10.0, 1.2
    # Distance to the key's centre line: a long arm along -x, a short arm along +y, a rounded bend.
    d_long = np.where(x <= corner_x - bend_r, np.abs(y), np.inf)
    d_short = np.where((y >= bend_r) & (y <= short_len), np.abs(x - corner_x), np.inf)
    bend_c = np.hypot(x - (corner_x - bend_r), y - bend_r)
    in_bend = (x > corner_x - bend_r) & (y < bend_r)
    d_bend = np.where(in_bend, np.abs(bend_c - bend_r), np.inf)
    return _hex_profile(np.minimum(np.minimum(d_long, d_short), d_bend), 2.5)


def _usb_plug(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.full(x.shape, NO_SURFACE)
    # Metal shell face: 12 x 12 mm, open end at x = -6, rounded long edges.
    shell = (np.abs(y) <= 6.0) & (x >= -6.0) & (x <= 6.0)
    edge = np.clip(np.abs(y) - 5.5, 0.0, None)
    out[shell] = (0.5 - np.sqrt(np.clip(0.25 - edge**2, 0.0, None)))[shell]
    # Two latch windows near the open end: the gel cannot follow into them.
    for cy in (-2.5, 2.5):
        window = (np.abs(y - cy) <= 1.1) & (np.abs(x + 3.2) <= 1.25)
        out[window] = 0.6
    # Plastic body behind the shell, set back 1 mm (the gripper holds the shell flat), grip ribs.
    body = (np.abs(y) <= 8.0) & (x > 6.3) & (x <= 12.0)
    out[body] = 1.0 + 0.08 * (1.0 + np.cos(2.0 * np.pi * x[body] / 1.2))
    return out


def _nut(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    across_flats, hole_r = 8.0, 2.5
    rho = np.hypot(x, y)
    angles = np.deg2rad([0.0, 60.0, 120.0])
    d_hex = np.max(np.abs(x[..., None] * np.cos(angles) + y[..., None] * np.sin(angles)), axis=-1)
    out = np.full(x.shape, NO_SURFACE)
    body = (d_hex <= across_flats / 2) & (rho >= hole_r)
    h = np.zeros(x.shape)
    h += np.clip(rho - 4.3, 0.0, None) * 0.6  # chamfered corners
    h += np.clip(hole_r + 0.3 - rho, 0.0, None) * 0.8  # countersunk hole edge
    out[body] = h[body]
    return out


def _screw(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    tip_x, head_x, head_end, shaft_r, head_r, pitch = -8.0, 4.0, 6.5, 1.5, 2.75, 0.5
    out = np.full(x.shape, NO_SURFACE)
    # Lying on its side the screw touches at the head and at the thread tip: the shaft rises between.
    rise = (head_r - shaft_r) * (x - tip_x) / (head_x - tip_x)
    threads = 0.12 * (1.0 - np.cos(2.0 * np.pi * (x + 0.08 * y) / pitch))
    shaft = (x >= tip_x) & (x < head_x) & (np.abs(y) < shaft_r)
    out[shaft] = (_cap(np.abs(y), shaft_r) + rise + threads)[shaft]
    head = (x >= head_x) & (x <= head_end) & (np.abs(y) < head_r)
    out[head] = _cap(np.abs(y), head_r)[head] + 0.1 * np.clip(x[head] - (head_end - 0.5), 0.0, None) / 0.5
    return out


def _strawberry(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    rx, rz = 7.0, 12.0
    ry = 4.0 + 2.5 * np.clip((x + rx) / (2 * rx), 0.0, 1.0)  # narrower towards the tip at -x
    q = (x / rx) ** 2 + (y / ry) ** 2
    out = np.full(x.shape, NO_SURFACE)
    inside = q < 1.0
    out[inside] = rz * (1.0 - np.sqrt(1.0 - q[inside])) * 0.35
    # Seed pits (achenes) on a staggered lattice, 1.6 mm apart, 0.12 mm deep.
    spacing = 1.6
    row = np.round(y / (spacing * 0.866))
    col = np.round((x - (row % 2) * spacing / 2) / spacing)
    cx = col * spacing + (row % 2) * spacing / 2
    cy = row * spacing * 0.866
    pit = np.clip(1.0 - np.hypot(x - cx, y - cy) / 0.3, 0.0, None)
    out[inside] += 0.12 * pit[inside]
    return out


_BUILDERS = {
    "ball": (_ball, 4.0, "small ball, 8 mm diameter"),
    "allen_key": (_allen_key, 1.25, "2.5 mm hex L-key lying on a flat face"),
    "usb_plug": (_usb_plug, 2.25, "USB-A plug, shell face with latch windows, plastic body"),
    "nut": (_nut, 3.0, "M5 hex nut, face down"),
    "screw": (_screw, 1.5, "M3 pan-head screw lying on its side"),
    "strawberry": (_strawberry, 6.0, "artificial strawberry with seed pits"),
}


def object_label(name: str) -> int:
    """Class index of an object (its position in :data:`OBJECT_NAMES`)."""
    if name not in OBJECT_NAMES:
        raise UnknownObject(f"unknown object {name!r}; known objects: {', '.join(OBJECT_NAMES)}")
    return OBJECT_NAMES.index(name)


@functools.cache
def get_object(name: str, pixel_mm: float = PIXEL_MM) -> TactileObject:
    """The library object ``name`` with its height map rasterised at ``pixel_mm`` (cached)."""
    label = object_label(name)
    build, roll_radius, description = _BUILDERS[name]
    x, y = _grid(pixel_mm)
    height = np.minimum(build(x, y), NO_SURFACE).astype(np.float32)
    height -= height.min()  # the tip touches the plane z = 0
    log.debug("rasterised object %s: %s px at %.4f mm/px", name, height.shape, pixel_mm)
    return TactileObject(name, label, description, height, pixel_mm, roll_radius)
