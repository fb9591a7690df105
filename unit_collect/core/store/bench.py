"""``unit-collect bench store``: write and random-read rates of the store vs the reference layout.

Frames: real GelSight Mini frames when the ``sim`` extra (taxim) is installed: the background and
24 ball presses of taxim's GelSight Mini calibration pack, 480x640, resized to 240x320 with
INTER_AREA as the capture pipeline does (:func:`real_frames`). Otherwise synthetic tactile-like frames
(:func:`tactile_like_frames`): a smooth three-colour LED gradient, a 7x9 grid of dark markers, a
moving Gaussian contact blob and Gaussian sensor noise (sigma 1 grey level), which compress about
like the real ones (pure noise would make every lossless codec look useless, a constant frame would
make them all look free). The summary says which were used.

Measured on one core (Blosc and OpenCV limited to one thread). Each rate is given twice: per
wall-clock second, and per CPU-second of this process (user + system time): on a quiet machine they
agree; on a shared, busy one the wall-clock figure drops with the share of the core we get, while the
CPU-second figure still says what one core can do. zarr-python is limited to one worker thread here
so that the zarr-indexed figures are one-core figures too. A target counts as met when the per
CPU-second figure meets it; the summary says when the wall-clock figure falls short (a busy machine).

What is measured:

(a) live writes through ``begin_episode``/``append`` (image + 6Dpose + timestamp + pose_valid per frame),
(b) random single-frame training reads through ``read_frames`` + ``cv2.resize`` to 128x160 (INTER_LINEAR),
    in ten rounds interleaved with (c), best round kept,
(c) the same read for diffusion_policy's default layout (about 2 MB time chunks, Blosc lz4 level 5,
    read through zarr indexing as its ReplayBuffer does), and the store's own layout read through
    zarr indexing (to show what the fast path buys),
(d) bytes per image frame on disk for each layout.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numcodecs
import numcodecs.blosc
import numpy as np
import zarr
from pydantic import BaseModel, Field

from unit_collect.core import conventions as cv
from unit_collect.core.store.codecs import IMAGE_BLOCK_BYTES, image_compressor
from unit_collect.core.store.maintenance import dir_bytes
from unit_collect.core.store.meta import EpisodeMeta
from unit_collect.core.store.store import EpisodeStore

logger = logging.getLogger(__name__)

WRITE_TARGET_FPS = 250.0
READ_TARGET_PER_S = 1000.0
READ_TARGET_SPEEDUP = 3.0
REFERENCE_CHUNK_BYTES = 2_000_000
READ_ROUNDS = 10


def real_frames() -> np.ndarray | None:
    """The 25 real GelSight Mini frames of taxim's calibration pack at 240x320 (BGR as stored), or
    ``None`` when taxim is not installed. Found without importing taxim (which would import jax)."""
    spec = importlib.util.find_spec("taxim")
    if spec is None or not spec.submodule_search_locations:
        return None
    pack = Path(next(iter(spec.submodule_search_locations))) / "calib" / "gelsight_mini" / "dataPack.npz"
    if not pack.exists():
        return None
    with np.load(pack) as data:
        images = np.concatenate([data["f0"][None], data["imgs"]])
    size = (cv.TACTILE_WIDTH, cv.TACTILE_HEIGHT)
    return np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in images])


def bench_frames(n: int, *, seed: int = 0) -> tuple[np.ndarray, str]:
    """Frames to benchmark with and a description of them (real ones when available)."""
    real = real_frames()
    if real is not None:
        return real, f"{len(real)} real GelSight Mini frames (taxim calibration pack, INTER_AREA to 240x320)"
    return tactile_like_frames(n, seed=seed), f"{n} synthetic tactile-like frames (taxim not installed)"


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
        img = background + blob - 60 * markers[..., None] + rng.normal(0, 1.0, (h, w, 3)).astype(np.float32)
        out[i] = np.clip(img, 0, 255).astype(np.uint8)
    return out


class Rate(BaseModel):
    """One measured rate."""

    per_s: float = Field(description="Items per wall-clock second.")
    per_cpu_s: float = Field(description="Items per CPU-second of this process (user + system).")

    def text(self, unit: str) -> str:
        return f"{self.per_s:7.0f} {unit} ({self.per_cpu_s:.0f} per CPU-s)"


class StoreBenchResult(BaseModel):
    """Figures of one ``unit-collect bench store`` run."""

    frames: int = Field(description="Frames written per layout.")
    source: str = Field(description="Which frames were used (real or synthetic).")
    reads: int = Field(description="Random single-frame reads per measurement.")
    write: Rate = Field(description="(a) live writes, default codec, frames.")
    read: Rate = Field(description="(b) read_frames + resize to 128x160, samples.")
    read_zarr_indexing: Rate = Field(description="The same store read through zarr indexing.")
    baseline_read: Rate = Field(description="(c) reference layout through zarr indexing.")
    speedup: float = Field(description="(b) / (c), wall-clock.")
    speedup_cpu: float = Field(description="(b) / (c), per CPU-second.")
    bytes_per_frame: float = Field(description="(d) default codec, image bytes on disk per frame.")
    baseline_bytes_per_frame: float = Field(description="(d) reference layout (Blosc lz4, ~2 MB chunks).")
    zstd_bytes_per_frame: float = Field(description="(d) image_codec='zstd' with 1-frame chunks.")
    lz4_bytes_per_frame: float = Field(description="(d) image_codec='lz4' with 1-frame chunks.")
    jpeg_bytes_per_frame: float = Field(description="(d) optional lossy JPEG q95 codec.")
    raw_bytes_per_frame: int = Field(description="Uncompressed frame size.")
    seconds: float

    def summary(self) -> str:
        """The figures as lines, with each target's verdict."""

        def verdict(cpu: float, wall: float, target: float) -> str:
            if cpu < target:
                return "BELOW target"
            return (
                "meets target"
                if wall >= target
                else "meets target per CPU-s (wall-clock below: busy machine)"
            )

        return "\n".join(
            [
                f"store benchmark: {self.frames} frames written, {self.reads} reads, one core, "
                f"{self.seconds:.1f} s; frames: {self.source}",
                f"(a) live write, default codec:      {self.write.text('frames/s')}  "
                f"target >= {WRITE_TARGET_FPS:.0f}: "
                + verdict(self.write.per_cpu_s, self.write.per_s, WRITE_TARGET_FPS),
                f"(b) random read + resize 128x160:   {self.read.text('samples/s')}  "
                f"target >= {READ_TARGET_PER_S:.0f}: "
                + verdict(self.read.per_cpu_s, self.read.per_s, READ_TARGET_PER_S),
                f"    same store via zarr indexing:   {self.read_zarr_indexing.text('samples/s')}",
                f"(c) reference layout (lz4, ~2 MB):  {self.baseline_read.text('samples/s')}",
                f"    speed-up (b)/(c): {self.speedup:.1f}x ({self.speedup_cpu:.1f}x per CPU-s)  "
                f"target >= {READ_TARGET_SPEEDUP:.0f}x: "
                + verdict(self.speedup_cpu, self.speedup, READ_TARGET_SPEEDUP),
                f"(d) bytes/frame: default {self.bytes_per_frame:,.0f}, "
                f"zstd {self.zstd_bytes_per_frame:,.0f}, lz4 {self.lz4_bytes_per_frame:,.0f}, "
                f"reference {self.baseline_bytes_per_frame:,.0f}, jpeg q95 {self.jpeg_bytes_per_frame:,.0f}, "
                f"raw {self.raw_bytes_per_frame:,}",
            ]
        )


def _resize(img: np.ndarray) -> np.ndarray:
    h, w = cv.MODEL_INPUT_HW
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)


def _rate(fn: Callable[[], object], count: int) -> Rate:
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return Rate(per_s=count / max(wall, 1e-9), per_cpu_s=count / max(cpu, 1e-9))


def _best(rates: list[Rate]) -> Rate:
    return Rate(per_s=max(r.per_s for r in rates), per_cpu_s=max(r.per_cpu_s for r in rates))


def _write_live(dataset: Path, pool: np.ndarray, frames: int, image_codec: str) -> tuple[Rate, EpisodeStore]:
    """Record one episode through the live writer as a recorder does; the rate includes the commit."""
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


class CodecFigures(BaseModel):
    """Encode/decode rate and size of one image codec on one core (``bench store --codecs``)."""

    codec: str
    encode_per_s: float
    decode_per_s: float
    ratio: float = Field(description="Raw bytes / encoded bytes.")


#: The candidates measured for the image codec (the first is the default).
CANDIDATE_CODECS: dict[str, Callable[[], Any]] = {
    "blosc lz4-5 bitshuffle (default)": lambda: image_compressor("lossless"),
    "blosc lz4-5 bitshuffle 256k blocks": lambda: numcodecs.Blosc(
        "lz4", 5, numcodecs.Blosc.BITSHUFFLE, blocksize=IMAGE_BLOCK_BYTES
    ),
    "blosc zstd-1 bitshuffle 256k blocks (zstd)": lambda: image_compressor("zstd"),
    "blosc zstd-1 bitshuffle, automatic blocks": lambda: numcodecs.Blosc(
        "zstd", 1, numcodecs.Blosc.BITSHUFFLE
    ),
    "blosc zstd-1 shuffle 256k blocks": lambda: numcodecs.Blosc(
        "zstd", 1, numcodecs.Blosc.SHUFFLE, blocksize=IMAGE_BLOCK_BYTES
    ),
    "blosc zstd-3 shuffle": lambda: numcodecs.Blosc("zstd", 3, numcodecs.Blosc.SHUFFLE),
    "blosc zstd-5 bitshuffle": lambda: numcodecs.Blosc("zstd", 5, numcodecs.Blosc.BITSHUFFLE),
    "blosc lz4-5 (diffusion_policy default)": lambda: image_compressor("lz4"),
    "jpeg q95 (lossy)": lambda: image_compressor("jpeg", jpeg_quality=95),
}


def run_codec_bench(frames: int = 40, *, seed: int = 0) -> list[CodecFigures]:
    """Encode and decode ``frames`` tactile-like 1-frame chunks with each candidate codec (per CPU-s,
    best of three passes: a shared machine's noise only ever makes a pass slower)."""
    numcodecs.blosc.set_nthreads(1)
    cv2.setNumThreads(1)
    pool, _source = bench_frames(frames, seed=seed)
    pool = pool[:frames]
    frames = len(pool)
    out = []
    for name, make in CANDIDATE_CODECS.items():
        codec = make()
        encoded = [codec.encode(f[None]) for f in pool]  # also warms the caches up

        def encode(c: Any = codec) -> None:
            for f in pool:
                c.encode(f[None])

        def decode(c: Any = codec, chunks: list = encoded) -> None:
            for b in chunks:
                c.decode(b)

        enc = max(_rate(encode, frames).per_cpu_s for _ in range(3))
        dec = max(_rate(decode, frames).per_cpu_s for _ in range(3))
        ratio = pool[0].nbytes * frames / sum(len(e) for e in encoded)
        out.append(CodecFigures(codec=name, encode_per_s=enc, decode_per_s=dec, ratio=ratio))
    return out


def _image_bytes(store: EpisodeStore) -> float:
    return dir_bytes(store.zarr_path / "data" / cv.TACTILE_KEY) / store.n_frames


def run_store_bench(
    frames: int = 600, reads: int = 1000, *, seed: int = 0, workdir: Path | None = None
) -> StoreBenchResult:
    """Run the benchmark in a temporary directory (under ``workdir`` if given) and return the figures."""
    if frames < 10 or reads < 10:
        raise ValueError("use at least 10 frames and 10 reads")
    with zarr.config.set({"threading.max_workers": 1}):
        return _run_store_bench(frames, reads, seed=seed, workdir=workdir)


def _run_store_bench(frames: int, reads: int, *, seed: int, workdir: Path | None) -> StoreBenchResult:
    numcodecs.blosc.set_nthreads(1)
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    pool, source = bench_frames(min(frames, 64), seed=seed)
    tmp = Path(tempfile.mkdtemp(prefix="unit-collect-bench-", dir=workdir))
    try:
        write, writer = _write_live(tmp / "default", pool, frames, "lossless")
        writer.close()
        store = EpisodeStore.open(tmp / "default", mode="r")
        idx = np.random.default_rng(seed).integers(0, frames, size=reads)
        arr = store.zarr_array(cv.TACTILE_KEY)
        ref = _reference_layout(tmp / "reference.zarr", pool, frames)
        readers: dict[str, Callable[[int], object]] = {
            "read": lambda i: _resize(store.read_frames(cv.TACTILE_KEY, [i])[0]),
            "via_zarr": lambda i: _resize(np.asarray(arr[i])),
            "baseline": lambda i: _resize(np.asarray(ref[i])),
        }
        # Interleave the three in rounds and keep each one's best round: on a shared machine the
        # load changes by the second, and noise only ever slows a round down.
        rounds: dict[str, list[Rate]] = {name: [] for name in readers}
        for part in np.array_split(idx, READ_ROUNDS):
            for name, fn in readers.items():
                sub = part if name == "read" else part[: max(2, len(part) // 4)]  # zarr reads are slower
                rounds[name].append(_rate(lambda f=fn, sub=sub: [f(int(i)) for i in sub], len(sub)))
        read, via_zarr, baseline = (_best(rounds[name]) for name in ("read", "via_zarr", "baseline"))
        sizes = {}
        for codec in ("zstd", "lz4", "jpeg"):
            _, other = _write_live(tmp / codec, pool, min(frames, 100), codec)
            sizes[codec] = _image_bytes(other)
            other.close()
        result = StoreBenchResult(
            frames=frames,
            source=source,
            reads=reads,
            write=write,
            read=read,
            read_zarr_indexing=via_zarr,
            baseline_read=baseline,
            speedup=read.per_s / baseline.per_s,
            speedup_cpu=read.per_cpu_s / baseline.per_cpu_s,
            bytes_per_frame=_image_bytes(store),
            baseline_bytes_per_frame=dir_bytes(tmp / "reference.zarr" / "data" / cv.TACTILE_KEY) / frames,
            zstd_bytes_per_frame=sizes["zstd"],
            lz4_bytes_per_frame=sizes["lz4"],
            jpeg_bytes_per_frame=sizes["jpeg"],
            raw_bytes_per_frame=int(pool[0].nbytes),
            seconds=time.perf_counter() - t0,
        )
        store.close()
        return result
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
