"""Rendering a contact: object pose -> gel height map -> taxim image -> markers displaced by shear.

``SimRenderer.render(obj, poses, anchors)`` turns ``T_sensor_object`` poses into ``(N, 240, 320, 3)``
uint8 BGR frames and their ``(N, 7, 9, 2)`` marker shear:

1. Height map: each render pixel casts a ray along the sensor's ``z`` onto the posed object's lower
   surface (a fixed-point iteration on the object's height map, exact for yaw and offsets, converging
   for the small tilts of a held object). Values are mm above the gel surface; <= 0 is in contact.
2. taxim (real GelSight Mini calibration, jax CPU) shades it; frames without contact reuse the
   background render. taxim returns RGB in [0, 1]; we store BGR uint8 (the conventions' order).
3. Markers: the gel sticks under the contact, so a marker moves with the object's surface point beneath
   it since the contact began (the ``anchor`` pose), fading with distance outside the contact patch and
   capped where the gel would slip. The 7x9 dots are drawn at rest position + shear.

The taxim stage dominates (about 50-90 ms per 240x320 frame on one core); ``render`` batches frames
(fixed batch size, so jax compiles once) and keeps rendered images in an on-disk cache keyed by a hash
of everything that determines them, so a replayed scenario or a re-made test dataset costs no taxim
time. jax's compiled programs are cached on disk too (first start 5-10 s, later starts about 1.5 s).
XLA runs single-threaded here (``--xla_cpu_multi_thread_eigen=false``): its threaded kernels made the same
frame differ by a few grey levels from run to run. The same height map at another position in a batch
can still differ slightly (XLA's batched FFT convolutions), so the dataset writer always batches an
episode the same way and its datasets are reproducible bit for bit.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import threading
import warnings
from pathlib import Path

import cv2
import numpy as np

from hardware.markers import MARKER_RADIUS_PX, draw_markers, marker_grid_px
from hardware.sim.objects import NO_SURFACE, PIXEL_MM, TactileObject
from unit_collect.core import geometry as geo
from unit_collect.core.conventions import MARKER_GRID, TACTILE_HEIGHT, TACTILE_WIDTH

log = logging.getLogger(__name__)

_DETERMINISTIC_XLA = "--xla_cpu_multi_thread_eigen=false"
RENDER_VERSION = "1"  # bump when the rendering changes, so cached frames are not reused
CALIB_WIDTH = 640  # taxim's GelSight Mini calibration is 480x640


def default_cache_dir() -> Path:
    """``$UNIT_COLLECT_CACHE`` or ``~/.cache/unit_collect``."""
    env = os.environ.get("UNIT_COLLECT_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "unit_collect"


@functools.lru_cache(maxsize=1)
def get_taxim():  # -> taxim's TaximJax (left untyped: jax is an optional dependency)
    """The process-wide taxim simulator on the GelSight Mini calibration (jax CPU), made once.

    jax's compiled programs are cached under ``default_cache_dir() / "jax"`` (shared by all renderers).
    """
    # XLA's multi-threaded CPU kernels split reductions by thread timing, so the same height map can
    # render a few grey levels differently from run to run; one thread makes frames reproducible and
    # is no slower on a shared 2-core machine. XLA reads the flag when its backend starts.
    flags = os.environ.get("XLA_FLAGS", "")
    if _DETERMINISTIC_XLA not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_DETERMINISTIC_XLA}".strip()
    # taxim runs on the CPU: without this jax probes for TPUs and GPUs and logs each failure.
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        import jax
        import taxim
    except ImportError as exc:
        raise ImportError(
            "the simulated GelSight Mini needs taxim and jax: pip install 'unit-collect[sim]'"
        ) from exc
    jax_cache = default_cache_dir() / "jax"
    jax_cache.mkdir(parents=True, exist_ok=True)
    # Persist compiled programs: taxim compiles ~60 small programs at start-up and one per batch shape.
    jax.config.update("jax_compilation_cache_dir", str(jax_cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:  # no public way to ask whether XLA_FLAGS could still take effect
        from jax._src.xla_bridge import backends_are_initialized

        late = backends_are_initialized() and _DETERMINISTIC_XLA not in flags
    except ImportError:
        late = False
    if late:
        log.warning("jax started before the simulator: its frames may vary by a few grey levels per run")
    log.info("starting taxim (GelSight Mini calibration, jax %s)", jax.default_backend())
    import taxim.taxim_jax as taxim_jax

    # taxim builds its shadow table with jnp.array on nested Python lists, which jax converts element by
    # element (~4.5 s of every start); through numpy first the same float32 table takes milliseconds.
    jnp = taxim_jax.jnp
    taxim_jax.jnp = _ListsThroughNumpy(jnp)
    try:
        with warnings.catch_warnings():  # taxim passes jit's deprecated `device=`: its business, not ours
            warnings.simplefilter("ignore", DeprecationWarning)
            return taxim.Taxim(calib_folder=taxim.CALIB_GELSIGHT_MINI, backend="jax", device="cpu")
    finally:
        taxim_jax.jnp = jnp


class _ListsThroughNumpy:
    """``jax.numpy`` whose ``array`` converts a Python list with numpy first (same values, same dtype)."""

    def __init__(self, jnp: object) -> None:
        self._jnp = jnp

    def __getattr__(self, name: str) -> object:
        return getattr(self._jnp, name)

    def array(self, obj: object, *args: object, **kwargs: object) -> object:
        if isinstance(obj, list):
            obj = np.asarray(obj)
        return self._jnp.array(obj, *args, **kwargs)


def pixel_mm_at(width: int) -> float:
    """Gel size of one pixel (mm) when rendering ``width`` pixels across (0.059 mm at 320)."""
    return PIXEL_MM * CALIB_WIDTH / width


def height_map(
    obj: TactileObject, T_sensor_object: np.ndarray, shape: tuple[int, int], iterations: int = 3
) -> np.ndarray:
    """Height (mm) of the posed object's lower surface above the gel at each pixel, ``(H, W)`` float32."""
    h, w = shape
    px = pixel_mm_at(w)
    xs = ((np.arange(w) + 0.5 - w / 2) * px).astype(np.float32)
    ys = ((np.arange(h) + 0.5 - h / 2) * px).astype(np.float32)
    gx, gy = np.meshgrid(xs, ys)
    t = np.asarray(T_sensor_object[:3], np.float64) * 1e3
    r = geo.quat_to_matrix(T_sensor_object[3:]).astype(np.float32)
    dx, dy = gx - t[0], gy - t[1]
    z = np.full((h, w), t[2], np.float32)  # first guess: the surface lies at the tip's height
    surface = np.zeros((h, w), bool)
    for _ in range(iterations):
        dz = z - t[2]
        # Object coordinates of the ray point (R^T d), then its surface point, back in sensor z.
        ox = r[0, 0] * dx + r[1, 0] * dy + r[2, 0] * dz
        oy = r[0, 1] * dx + r[1, 1] * dy + r[2, 1] * dz
        oh = obj.sample(ox, oy)
        surface = oh < NO_SURFACE / 2
        z_new = r[2, 0] * ox + r[2, 1] * oy + r[2, 2] * oh + t[2]
        z = np.where(surface, z_new, z).astype(np.float32)
    return np.where(surface, z, NO_SURFACE).astype(np.float32)


def marker_shear_px(
    heights_mm: np.ndarray,
    T_sensor_object: np.ndarray,
    anchor: np.ndarray,
    *,
    falloff_mm: float = 1.5,
    max_shear_mm: float = 0.5,
) -> np.ndarray:
    """Marker displacement ``(7, 9, 2)`` px at 240x320 for the contact ``heights_mm`` (any render size).

    A gel point under the contact follows the object's surface point above it since touch-down
    (``anchor`` -> ``T_sensor_object``); outside the contact patch the motion fades with a Gaussian of
    ``falloff_mm``, and it is capped at ``max_shear_mm`` (beyond that the gel slips).
    """
    grid = marker_grid_px()  # (7, 9, 2) at 240x320
    contact = heights_mm <= 0.0
    if not contact.any():
        return np.zeros((*MARKER_GRID, 2), np.float32)
    h, w = heights_mm.shape
    px_render = pixel_mm_at(w)
    px_out = pixel_mm_at(TACTILE_WIDTH)
    # Distance (mm) of every pixel from the contact patch, sampled at the markers.
    dist = cv2.distanceTransform((~contact).astype(np.uint8), cv2.DIST_L2, 5) * px_render
    mx = np.clip((grid[..., 0] * w / TACTILE_WIDTH).astype(int), 0, w - 1)
    my = np.clip((grid[..., 1] * h / TACTILE_HEIGHT).astype(int), 0, h - 1)
    weight = np.exp(-0.5 * (dist[my, mx] / falloff_mm) ** 2)
    # Marker positions in the sensor frame (mm, on the gel plane).
    p = np.zeros((*MARKER_GRID, 3))
    p[..., 0] = (grid[..., 0] - TACTILE_WIDTH / 2) * px_out
    p[..., 1] = (grid[..., 1] - TACTILE_HEIGHT / 2) * px_out
    motion = geo.pose_compose(T_sensor_object, geo.pose_inverse(anchor))  # anchor -> now, sensor frame
    moved = geo.quat_rotate(motion[3:], p * 1e-3) * 1e3 + motion[:3] * 1e3
    disp = (moved - p)[..., :2]
    norm = np.linalg.norm(disp, axis=-1, keepdims=True)
    disp = np.where(norm > max_shear_mm, disp * max_shear_mm / np.maximum(norm, 1e-9), disp)  # slip
    return (disp * weight[..., None] / px_out).astype(np.float32)


def prune_cache(folder: Path, max_mb: float) -> int:
    """Delete the least recently written files under ``folder`` until it holds at most ``max_mb``; count."""
    if not folder.is_dir():
        return 0
    files = []
    for path in folder.rglob("*.png"):
        try:
            st = path.stat()
        except OSError:  # removed by another process meanwhile
            continue
        files.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in files)
    removed = 0
    for _, size, path in sorted(files):
        if total <= max_mb * 1e6:
            break
        path.unlink(missing_ok=True)
        total -= size
        removed += 1
    if removed:
        log.info("sim frame cache %s: removed %d old frames (limit %.0f MB)", folder, removed, max_mb)
    return removed


class SimRenderer:
    """Renders contacts of library objects through taxim, with markers, batching and a disk cache.

    ``render_size`` is the resolution taxim works at (``(240, 320)`` default; ``(480, 640)`` is the
    calibration's own and about 2-4x slower); output frames are always 240x320. Rendered frames are
    cached under ``cache_dir / "sim_frames"`` (default :func:`default_cache_dir`), oldest dropped
    beyond ``max_cache_mb``.
    """

    def __init__(
        self,
        *,
        render_size: tuple[int, int] = (TACTILE_HEIGHT, TACTILE_WIDTH),
        with_shadow: bool = False,
        markers: bool = True,
        batch_size: int = 4,
        cache_dir: str | Path | None = None,
        disk_cache: bool = True,
        max_cache_mb: float = 2000.0,
    ) -> None:
        self.render_size = render_size
        self.with_shadow = with_shadow
        self.markers = markers
        self.batch_size = batch_size
        self.cache_root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.disk_cache = disk_cache
        self._frame_dir = self.cache_root / "sim_frames"
        if disk_cache:
            prune_cache(self._frame_dir, max_cache_mb)  # about 100 kB per frame: 2 GB is ~20k frames
        self._background: np.ndarray | None = None
        self._lock = threading.Lock()  # one taxim call at a time (jax is thread-safe; CPU is the limit)
        self.stats = {"taxim_frames": 0, "cache_hits": 0, "background_frames": 0}

    # --- public -----------------------------------------------------------------------------------
    def render(
        self, obj: TactileObject, poses: np.ndarray, anchors: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``(N, 240, 320, 3)`` uint8 BGR and shear ``(N, 7, 9, 2)`` px for poses ``(N, 7)``."""
        images, shear, _ = self.render_with_contact(obj, poses, anchors)
        return images, shear

    def render_with_contact(
        self, obj: TactileObject, poses: np.ndarray, anchors: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`render` plus the true contact area ``(N,)`` float32 in mm^2: the gel area (inside the
        sensor's field of view) that the posed object touches or presses into (height map < 0, as taxim)."""
        poses = np.asarray(poses, np.float64).reshape(-1, 7)
        anchors = poses if anchors is None else np.asarray(anchors, np.float64).reshape(-1, 7)
        n = len(poses)
        heights = [height_map(obj, p, self.render_size) for p in poses]
        shading = self._shade(obj, poses, heights)
        images = np.empty((n, TACTILE_HEIGHT, TACTILE_WIDTH, 3), np.uint8)
        shear = np.zeros((n, *MARKER_GRID, 2), np.float32)
        grid = marker_grid_px()
        for i in range(n):
            shear[i] = marker_shear_px(heights[i], poses[i], anchors[i])
            img = shading[i].copy()
            if self.markers:
                draw_markers(img, grid + shear[i], MARKER_RADIUS_PX)
            images[i] = img
        px_mm = pixel_mm_at(self.render_size[1])
        area = np.array([(hm < 0.0).sum() * px_mm * px_mm for hm in heights], np.float32)
        return images, shear, area

    def background(self) -> np.ndarray:
        """The no-contact frame (240x320 BGR uint8, no markers)."""
        if self._background is None:
            key = hashlib.sha1(f"{RENDER_VERSION}|background|{self.render_size}|{self.with_shadow}".encode())
            cached = self._load(key.hexdigest())
            if cached is None:
                cached = self._taxim([np.full(self.render_size, NO_SURFACE, np.float32)])[0]
                self._store(key.hexdigest(), cached)
            self._background = cached
        return self._background

    def warm_up(self) -> None:
        """Start taxim and compile both programs :meth:`render` uses, one frame and a full batch
        (seconds), before frames are due: a shape first met mid-stream would stall it while it compiles."""
        self.background()
        flat = np.full(self.render_size, NO_SURFACE, np.float32)
        self._taxim([flat])  # the background may come from the disk cache: compile this shape anyway
        self._taxim([flat] * self.batch_size)

    # --- internals --------------------------------------------------------------------------------
    def _shade(self, obj: TactileObject, poses: np.ndarray, heights: list[np.ndarray]) -> list[np.ndarray]:
        """Marker-free shaded frames: background, disk cache or taxim (batched)."""
        out: list[np.ndarray | None] = [None] * len(poses)
        todo: list[int] = []
        keys: list[str] = []
        for i, hm in enumerate(heights):
            if hm.min() > 0.0:
                out[i] = self.background()
                self.stats["background_frames"] += 1
                continue
            key = self._key(obj, poses[i])
            cached = self._load(key)
            if cached is not None:
                out[i] = cached
                self.stats["cache_hits"] += 1
                continue
            todo.append(i)
            keys.append(key)
        for start in range(0, len(todo), self.batch_size):
            idx = todo[start : start + self.batch_size]
            rendered = self._taxim([heights[i] for i in idx])
            for i, img, key in zip(idx, rendered, keys[start : start + self.batch_size], strict=True):
                out[i] = img
                self._store(key, img)
        return [o for o in out if o is not None]

    def _taxim(self, heights: list[np.ndarray]) -> list[np.ndarray]:
        """taxim on a padded batch: RGB [0, 1] -> BGR uint8 at 240x320."""
        sim = get_taxim()
        n = len(heights)
        batch = self.batch_size if n > 1 else 1  # fixed shapes: jax compiles each shape once
        stack = np.full((max(batch, n), *self.render_size), NO_SURFACE, np.float32)
        stack[:n] = np.stack(heights)
        with self._lock:
            rgb = np.asarray(sim.render(stack, with_shadow=self.with_shadow))[:n]
        self.stats["taxim_frames"] += n
        frames = []
        for img in rgb:
            bgr = np.ascontiguousarray((np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)[..., ::-1])
            if bgr.shape[:2] != (TACTILE_HEIGHT, TACTILE_WIDTH):
                bgr = cv2.resize(bgr, (TACTILE_WIDTH, TACTILE_HEIGHT), interpolation=cv2.INTER_AREA)
            frames.append(bgr)
        return frames

    def _key(self, obj: TactileObject, pose: np.ndarray) -> str:
        q = np.round(np.concatenate([pose[:3] * 1e6, geo.canonical_quat(pose[3:]) * 1e6])).astype(np.int64)
        text = (
            f"{RENDER_VERSION}|{obj.name}|{obj.pixel_mm}|{self.render_size}|{self.with_shadow}|{q.tolist()}"
        )
        return hashlib.sha1(text.encode()).hexdigest()

    def _path(self, key: str) -> Path:
        return self._frame_dir / key[:2] / f"{key}.png"

    def _load(self, key: str) -> np.ndarray | None:
        if not self.disk_cache:
            return None
        path = self._path(key)
        if not path.exists():
            return None
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        return img if img is not None and img.shape == (TACTILE_HEIGHT, TACTILE_WIDTH, 3) else None

    def _store(self, key: str, img: np.ndarray) -> None:
        if not self.disk_cache:
            return
        path = self._path(key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp.png")
            cv2.imwrite(str(tmp), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            os.replace(tmp, path)  # atomic: a reader never sees half a file
        except OSError as exc:  # a full or read-only cache must not stop rendering
            log.warning("sim frame cache %s not writable (%s); caching off", self._frame_dir, exc)
            self.disk_cache = False
