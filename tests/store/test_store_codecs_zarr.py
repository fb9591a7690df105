"""Our own zarr chunk reader/writer (chunks.py, codecs.py) against zarr-python, for every codec: chunks
we write read identically through zarr-python, and chunks zarr-python writes read identically through
ours (dev check of issue 9, step 8)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from unit_collect.core import conventions as cv
from unit_collect.core.store import codecs
from unit_collect.core.store.chunks import ChunkArray, array_meta

CODECS = [*codecs.IMAGE_CODECS, "lowdim"]


def _frames(n: int) -> np.ndarray:
    """Smooth frames with some detail (compressible like tactile images, not constant)."""
    y, x = np.mgrid[0 : cv.TACTILE_HEIGHT, 0 : cv.TACTILE_WIDTH]
    base = np.stack([(x // 3) % 256, (y // 2) % 256, (x + y) % 256], axis=-1)
    return np.stack([(base + 17 * i) % 256 for i in range(n)]).astype(np.uint8)


def _case(name: str) -> tuple[np.ndarray, tuple[int, ...], object]:
    """(rows, chunks, compressor) for a codec: image codecs on 1-frame image chunks, the low-dim codec
    on 6D poses in multi-row chunks (a partly filled last chunk too)."""
    if name == "lowdim":
        rows = np.random.default_rng(0).normal(size=(37, 7)).astype(np.float32)
        return rows, (16, 7), codecs.lowdim_compressor()
    return _frames(5), (1, *cv.TACTILE_SHAPE), codecs.image_compressor(name)


@pytest.mark.parametrize("name", CODECS)
def test_chunks_we_write_read_identically_through_zarr(tmp_path: Path, name: str) -> None:
    rows, chunks, compressor = _case(name)
    meta = array_meta((0, *rows.shape[1:]), chunks, rows.dtype, compressor)
    ours = ChunkArray(tmp_path / "a", "a", meta, strict=True)
    ours.array_dir.mkdir()
    ours.write_rows(0, rows[:3])  # two writes: the second rewrites a partly filled chunk
    ours.write_rows(3, rows[3:])
    (ours.array_dir / ".zarray").write_bytes(ours.meta_bytes(len(rows)))
    ours.set_rows(len(rows))
    theirs = zarr.open_array(str(tmp_path / "a"), mode="r", zarr_format=2)
    got = theirs[:]
    np.testing.assert_array_equal(got, ours.read_range(0, len(rows)))
    if name != "jpeg":  # lossless: exactly what was written
        np.testing.assert_array_equal(got, rows)
    else:  # lossy, but the same bytes decode the same way, and close to the frames
        assert np.abs(got.astype(int) - rows.astype(int)).mean() < 3


@pytest.mark.parametrize("name", CODECS)
def test_chunks_zarr_writes_read_identically_through_ours(tmp_path: Path, name: str) -> None:
    rows, chunks, compressor = _case(name)
    arr = zarr.create_array(
        str(tmp_path / "z"),
        shape=rows.shape,
        chunks=chunks,
        dtype=rows.dtype,
        compressors=compressor,
        zarr_format=2,
    )
    arr[:] = rows
    ours = ChunkArray.open(tmp_path / "z", "z", strict=True)
    assert ours is not None
    theirs = zarr.open_array(str(tmp_path / "z"), mode="r", zarr_format=2)[:]
    np.testing.assert_array_equal(ours.read_range(0, len(rows)), theirs)
    picked = np.array([4, 0, 2, 2]) % len(rows)  # any order, repeats
    np.testing.assert_array_equal(ours.read_rows(picked), theirs[picked])
    if name != "jpeg":  # our encoder gives zarr's bytes, chunk for chunk (a padded last one too)
        for c in range(ours.n_chunks()):
            assert ours.encode_chunk(ours.decode_chunk(c)) == ours.chunk_path(c).read_bytes()
