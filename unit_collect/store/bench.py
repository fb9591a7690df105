"""``unit-collect bench store``: write and random-read rates of the store vs the reference layout.

Frames are synthetic but tactile-like (:func:`tactile_like_frames`): a smooth three-colour
illumination gradient like a GelSight Mini's background, a 7x9 grid of dark markers, a moving
Gaussian contact blob that tints and shades the gel, and Gaussian sensor noise (sigma 2.5 grey
levels). Pure noise would make every codec look bad and a constant frame would make them all look
free; this sits in between, close to real frames (lossless ratio ~1.4-1.5x).

Measured on one core (Blosc and OpenCV limited to one thread):
(a) live writes through ``begin_episode``/``append`` (image + 6Dpose + timestamp + pose_valid per frame),
(b) random single-frame training reads through ``read_frames`` + ``cv2.resize`` to 128x160 (INTER_LINEAR),
(c) the same read for diffusion_policy's default layout (about 2 MB time chunks, Blosc lz4 level 5,
    read through zarr indexing as its ReplayBuffer does), and the store's own layout read through
    zarr indexing (to show what the fast path buys),
(d) bytes per image frame on disk for each layout.
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numcodecs
import numcodecs.blosc
import numpy as np
import zarr
from pydantic import BaseModel, Field

from unit_collect import conventions as cv
from unit_collect.store.maintenance import dir_bytes
from unit_collect.store.meta import EpisodeMeta
from unit_collect.store.store import EpisodeStore

logger = logging.getLogger(__name__)

WRITE_TARGET_FPS = 250.0
READ_TARGET_PER_S = 1000.0
READ_TARGET_SPEEDUP = 3.0
REFERENCE_CHUNK_BYTES = 2_000_000


def tactile_like_frames(n: int, *, seed: int = 0) -> np.ndarray:
    """``(n, 240, 320, 3)`` uint8 BGR frames that look and compress like GelSight Mini frames."""
    rng = np.random.default_rng(seed)
    h, w = cv.TACTILE_HEIGHT, cv.TACTILE_WIDTH
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    background = np.stack(
        [90 + 40 * xx / w, 110 + 30 * yy / h, 130 - 20 * (xx + yy) / (w + h)], axis=-1
    )  # (H, W, 3) smooth LED gradient
    markers = np.zeros((h, w), np.float32)
    rows, cols = cv.MARKER_GRID
    for r in range(rows):
        for c in range(cols):
            cy, cx = (r + 0.5) * h / rows, (c + 0.5) * w / cols
            markers += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 8.0)
    out = np.empty((n, h, w, 3), np.uint8)
    tint = np.array([40.0, -25.0, 30.0], np.float32)
    for i in range(n):
        cx, cy = w / 2 + 50 * math.sin(i / 7), h / 2 + 40 * math.cos(i / 5)
        radius = 25 + 15 * (0.5 + 0.5 * math.sin(i / 3))
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / radius**2)[..., None] * tint
        img = background + blob - 60 * markers[..., None] + rng.normal(0, 2.5, (h, w, 3)).astype(np.float32)
        out[i] = np.clip(img, 0, 255).astype(np.uint8)
    return out


class StoreBenchResult(BaseModel):
    """Figures of one ``unit-collect bench store`` run."""

    frames: int = Field(description="Frames written per layout.")
    reads: int = Field(description="Random single-frame reads per measurement.")
    write_fps: float = Field(description="(a) live-write rate, default codec, one core, frames/s.")
    read_per_s: float = Field(description="(b) read_frames + resize to 128x160, one core, samples/s.")
    read_zarr_indexing_per_s: float = Field(description="Same store read through zarr indexing.")
    baseline_read_per_s: float = Field(description="(c) reference layout through zarr indexing.")
    speedup: float = Field(description="(b) / (c).")
    bytes_per_frame: float = Field(description="(d) default codec, image bytes on disk per frame.")
    baseline_bytes_per_frame: float = Field(description="(d) reference layout (Blosc lz4, ~2 MB chunks).")
    jpeg_bytes_per_frame: float = Field(description="(d) optional lossy JPEG q95 codec.")
    raw_bytes_per_frame: int = Field(description="Uncompressed frame size.")
    seconds: float

    def summary(self) -> str:
        """The figures as lines, with each target's verdict."""

        def verdict(ok: bool) -> str:
            return "meets target" if ok else "BELOW target"

        return "\n".join(
            [
                f"store benchmark: {self.frames} frames of 240x320x3 tactile-like images, "
                f"{self.reads} reads, one core, {self.seconds:.1f} s",
                f"(a) live write, default codec:            {self.write_fps:8.0f} frames/s  "
                f"(target >= {WRITE_TARGET_FPS:.0f}: {verdict(self.write_fps >= WRITE_TARGET_FPS)})",
                f"(b) random read + resize 128x160:         {self.read_per_s:8.0f} samples/s "
                f"(target >= {READ_TARGET_PER_S:.0f}: {verdict(self.read_per_s >= READ_TARGET_PER_S)})",
                f"    same store via zarr indexing:         {self.read_zarr_indexing_per_s:8.0f} samples/s",
                f"(c) reference layout (lz4, ~2 MB chunks): {self.baseline_read_per_s:8.0f} samples/s "
                f"-> speed-up {self.speedup:.1f}x "
                f"(target >= {READ_TARGET_SPEEDUP:.0f}x: {verdict(self.speedup >= READ_TARGET_SPEEDUP)})",
                f"(d) bytes/frame: default {self.bytes_per_frame:,.0f}, "
                f"reference {self.baseline_bytes_per_frame:,.0f}, jpeg q95 {self.jpeg_bytes_per_frame:,.0f}, "
                f"raw {self.raw_bytes_per_frame:,}",
            ]
        )


def _resize(img: np.ndarray) -> np.ndarray:
    h, w = cv.MODEL_INPUT_HW
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)


def _rate(fn, count: int) -> float:
    start = time.perf_counter()
    fn()
    return count / max(time.perf_counter() - start, 1e-9)


def _write_live(dataset: Path, pool: np.ndarray, frames: int, image_codec: str) -> tuple[float, EpisodeStore]:
    store = EpisodeStore.create(dataset, image_codec=image_codec)  # type: ignore[arg-type]
    pose = np.zeros(7, np.float32)
    pose[6] = 1.0

    def write() -> None:
        with store.begin_episode(EpisodeMeta(object="bench")) as ep:
            for i in range(frames):
                ep.append(
                    {
                        cv.TACTILE_KEY: pool[i % len(pool)],
                        cv.POSE6D_KEY: pose,
                        cv.TIMESTAMP_KEY: i / 10.0,
                        cv.POSE_VALID_KEY: True,
                    }
                )

    return _rate(write, frames), store


def _reference_layout(path: Path, pool: np.ndarray, frames: int) -> zarr.Array:
    """diffusion_policy's default image layout: ~2 MB time chunks, Blosc lz4 level 5, no shuffle."""
    per_frame = int(np.prod(pool.shape[1:]))
    chunk = max(1, REFERENCE_CHUNK_BYTES // per_frame)
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    arr = root.require_group("data").create_array(
        cv.TACTILE_KEY,
        shape=(frames, *pool.shape[1:]),
        chunks=(chunk, *pool.shape[1:]),
        dtype="uint8",
        compressors=numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE),
    )
    for s in range(0, frames, chunk):
        e = min(frames, s + chunk)
        arr[s:e] = pool[np.arange(s, e) % len(pool)]
    return arr


def run_store_bench(
    frames: int = 600, reads: int = 1000, *, seed: int = 0, workdir: Path | None = None
) -> StoreBenchResult:
    """Run the benchmark in a temporary directory (``workdir`` if given) and return the figures."""
    if frames < 10 or reads < 10:
        raise ValueError("use at least 10 frames and 10 reads")
    numcodecs.blosc.set_nthreads(1)
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    pool = tactile_like_frames(min(frames, 64), seed=seed)
    tmp = Path(tempfile.mkdtemp(prefix="unit-collect-bench-", dir=workdir))
    try:
        write_fps, store = _write_live(tmp / "default", pool, frames, "lossless")
        store.close()
        store = EpisodeStore.open(tmp / "default", mode="r")
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, frames, size=reads)

        def fast() -> None:
            for i in idx:
                _resize(store.read_frames(cv.TACTILE_KEY, [i])[0])

        arr = store.zarr_array(cv.TACTILE_KEY)

        def via_zarr() -> None:
            for i in idx:
                _resize(np.asarray(arr[int(i)]))

        read_per_s = _rate(fast, reads)
        zarr_per_s = _rate(via_zarr, max(10, reads // 4)) if reads else 0.0
        ref = _reference_layout(tmp / "reference.zarr", pool, frames)

        def baseline() -> None:
            for i in idx[: max(10, reads // 4)]:
                _resize(np.asarray(ref[int(i)]))

        baseline_per_s = _rate(baseline, max(10, reads // 4))
        jpeg_fps, jpeg_store = _write_live(tmp / "jpeg", pool, min(frames, 200), "jpeg")
        del jpeg_fps
        result = StoreBenchResult(
            frames=frames,
            reads=reads,
            write_fps=write_fps,
            read_per_s=read_per_s,
            read_zarr_indexing_per_s=zarr_per_s,
            baseline_read_per_s=baseline_per_s,
            speedup=read_per_s / baseline_per_s,
            bytes_per_frame=dir_bytes(tmp / "default" / "replay_buffer.zarr" / "data" / cv.TACTILE_KEY)
            / frames,
            baseline_bytes_per_frame=dir_bytes(tmp / "reference.zarr" / "data" / cv.TACTILE_KEY) / frames,
            jpeg_bytes_per_frame=dir_bytes(jpeg_store.zarr_path / "data" / cv.TACTILE_KEY)
            / jpeg_store.n_frames,
            raw_bytes_per_frame=int(pool[0].nbytes),
            seconds=time.perf_counter() - t0,
        )
        jpeg_store.close()
        store.close()
        return result
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
