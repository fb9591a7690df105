"""Compressors and chunk sizes for each kind of array, chosen by measurement (docs/benchmarks.md).

Measured on real GelSight Mini frames (taxim's calibration pack, 240x320 after INTER_AREA), one core:

- Images (:func:`unit_collect.core.conventions.is_image`: uint8 ``(H, W[, C])``, at least 32x32): one
  frame per chunk, so a random
  training read decodes exactly one small file. Default ``"lossless"`` = Blosc **lz4 level 5 with
  bit-shuffle** (Blosc's automatic block size; forcing larger blocks changed nothing measurable):
  ~1.5x smaller than raw, encodes ~3,000-3,500 frames/s, and gives ~3,500-4,000 random reads +
  resizes per second per core, about 3x diffusion_policy's layout. Real frames are smooth, so
  bit-shuffling helps them.
- ``"zstd"``: Blosc zstd level 1, bit-shuffle, 256 KiB blocks (a whole frame per block: as fast as
  the automatic blocks and 3 % smaller): the smallest lossless choice that still records live
  (~1.8x, ~1,600 frames/s to encode), but random reads are ~30 % slower than the default.
- ``"lz4"``: Blosc lz4 level 5 without shuffle (diffusion_policy's default): fastest, but does not
  compress tactile frames at all (1.0x).
- ``"jpeg"`` (lossy, opt-in): :class:`JpegCodec` via OpenCV, ~10x smaller. A plain zarr reader needs
  ``import unit_collect.core.store`` (which registers the codec with numcodecs) to decode it.
- Everything else (poses, timestamps, labels, shear): Blosc zstd level 5 with byte shuffle, time
  chunks of about 64 KiB (cheap to rewrite when a live episode appends).
"""

from __future__ import annotations

from typing import Any, Literal, get_args

import numcodecs
import numpy as np
from numcodecs.abc import Codec
from numcodecs.compat import ensure_contiguous_ndarray, ndarray_copy

from unit_collect.core import conventions as cv

ImageCodecName = Literal["lossless", "zstd", "lz4", "jpeg"]
IMAGE_CODECS: tuple[str, ...] = get_args(ImageCodecName)
IMAGE_BLOCK_BYTES = 256 * 1024

LOWDIM_CHUNK_BYTES = 64 * 1024
LOWDIM_MAX_CHUNK_FRAMES = 8192

#: Expected per-frame shape and dtype of the standard keys (any other key is free-form).
STANDARD_KEYS: dict[str, tuple[tuple[int, ...], np.dtype]] = {
    cv.TACTILE_KEY: (cv.TACTILE_SHAPE, np.dtype(np.uint8)),
    cv.POSE6D_KEY: ((cv.POSE6D_DIM,), np.dtype(np.float32)),
    cv.POSE3D_KEY: ((cv.POSE3D_DIM,), np.dtype(np.float32)),
    cv.TRUE_POSE6D_KEY: ((cv.POSE6D_DIM,), np.dtype(np.float32)),
    cv.TIMESTAMP_KEY: ((), np.dtype(np.float64)),
    cv.POSE_VALID_KEY: ((), np.dtype(np.bool_)),
    cv.LABEL_KEY: ((), np.dtype(np.int64)),
    cv.SHEAR_KEY: ((*cv.MARKER_GRID, 2), np.dtype(np.float32)),
}


class JpegCodec(Codec):
    """Lossy JPEG for one uint8 ``(1, H, W, 3)`` or ``(1, H, W)`` image chunk (OpenCV, BGR order kept).

    The chunk shape is stored in a 12-byte header so decode needs no outside information.
    """

    codec_id = "unit_collect_jpeg"

    def __init__(self, quality: int = 95):
        if not 1 <= int(quality) <= 100:
            raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
        self.quality = int(quality)

    def encode(self, buf: Any) -> bytes:
        arr = np.asarray(buf)
        if arr.dtype != np.uint8 or arr.ndim not in (3, 4) or arr.shape[0] != 1:
            raise ValueError(f"JpegCodec encodes one uint8 image per chunk, got {arr.dtype} {arr.shape}")
        import cv2  # imported here: opening a store should not pay for OpenCV unless JPEG is used

        img = arr[0]
        ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise ValueError("OpenCV failed to JPEG-encode the frame")
        channels = img.shape[2] if img.ndim == 3 else 0
        header = np.array([img.shape[0], img.shape[1], channels], dtype="<u4").tobytes()
        return header + enc.tobytes()

    def decode(self, buf: Any, out: Any = None) -> Any:
        import cv2

        data = ensure_contiguous_ndarray(buf).view(np.uint8)
        height, width, channels = (int(v) for v in data[:12].view("<u4"))
        flag = cv2.IMREAD_COLOR if channels else cv2.IMREAD_GRAYSCALE
        img = cv2.imdecode(data[12:], flag)
        if img is None or img.shape[:2] != (height, width):
            raise ValueError("corrupt JPEG chunk")
        return ndarray_copy(img, out) if out is not None else img

    def get_config(self) -> dict[str, Any]:
        return {"id": self.codec_id, "quality": self.quality}


numcodecs.register_codec(JpegCodec)


def image_compressor(name: str, *, jpeg_quality: int = 95) -> Codec:
    """The compressor for image arrays named by ``name`` (one of :data:`IMAGE_CODECS`)."""
    if name == "lossless":
        return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.BITSHUFFLE)
    if name == "zstd":
        return numcodecs.Blosc(
            cname="zstd", clevel=1, shuffle=numcodecs.Blosc.BITSHUFFLE, blocksize=IMAGE_BLOCK_BYTES
        )
    if name == "lz4":
        return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    if name == "jpeg":
        return JpegCodec(quality=jpeg_quality)
    raise ValueError(f"unknown image codec {name!r}: choose one of {', '.join(IMAGE_CODECS)}")


def lowdim_compressor() -> Codec:
    """The compressor for non-image arrays (poses, timestamps, labels, shear)."""
    return numcodecs.Blosc(cname="zstd", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)


def chunk_frames(frame_shape: tuple[int, ...], dtype: np.dtype) -> int:
    """Time-chunk length: 1 for images, about 64 KiB worth of frames otherwise."""
    if cv.is_image(frame_shape, dtype):
        return 1
    frame_bytes = max(1, int(np.prod(frame_shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
    return int(np.clip(LOWDIM_CHUNK_BYTES // frame_bytes, 1, LOWDIM_MAX_CHUNK_FRAMES))


def compressor_for(
    frame_shape: tuple[int, ...], dtype: np.dtype, image_codec: str, jpeg_quality: int
) -> Codec:
    """The compressor for a new array with this per-frame shape and dtype."""
    if cv.is_image(frame_shape, dtype):
        if image_codec == "jpeg" and not (len(frame_shape) == 2 or frame_shape[2] in (1, 3)):
            return image_compressor("lossless")
        return image_compressor(image_codec, jpeg_quality=jpeg_quality)
    return lowdim_compressor()
