"""Deterministic episodes for the store tests: each value encodes (episode, frame) so reads can be checked."""

from __future__ import annotations

from pathlib import Path

import numcodecs
import numpy as np
import zarr

from unit_collect.core import conventions as cv
from unit_collect.core.store import EpisodeStore


def frame(episode: int, i: int) -> dict[str, np.ndarray | float | bool]:
    """Frame ``i`` of episode number ``episode``: every value encodes (episode, i) so reads can be checked."""
    img = np.zeros(cv.TACTILE_SHAPE, np.uint8)
    img[..., 0] = episode % 256
    img[..., 1] = i % 256
    img[::7, ::5, 2] = (episode * 31 + i) % 256  # some structure so the codec has work to do
    pose = np.array([episode, i, 0.5, 0.0, 0.0, 0.0, 1.0], np.float32)
    return {
        cv.TACTILE_KEY: img,
        cv.POSE6D_KEY: pose,
        cv.TIMESTAMP_KEY: 1000.0 * episode + 0.1 * i,
        cv.POSE_VALID_KEY: i % 5 != 0,
    }


def episode_arrays(episode: int, n: int) -> dict[str, np.ndarray]:
    """The ``n`` frames of :func:`frame` stacked per key (for ``add_episode``)."""
    frames = [frame(episode, i) for i in range(n)]
    return {k: np.stack([np.asarray(f[k]) for f in frames]) for k in frames[0]}


def check_episode(store: EpisodeStore, index: int, episode: int, n: int | None = None) -> None:
    """Assert that the store's episode ``index`` holds exactly the frames :func:`frame` made."""
    sl = store.episode_slice(index)
    n = sl.stop - sl.start if n is None else n
    assert sl.stop - sl.start == n
    want = episode_arrays(episode, n)
    for key, arr in want.items():
        got = store.read_range(key, sl.start, sl.stop)
        np.testing.assert_array_equal(got, arr, err_msg=f"{key} of episode {index}")


def write_plain_store(
    dataset: Path,
    lengths: list[int],
    *,
    seed: int = 3,
    image_chunk: int = 8,
    rows: dict[str, int] | None = None,
) -> dict[str, np.ndarray]:
    """A replay buffer as diffusion_policy's ReplayBuffer writes one: lz4, multi-frame chunks, no attrs.

    ``seed`` picks the frames; ``rows`` cuts an array short of ``episode_ends[-1]`` (a damaged store)."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    arrays = {
        "tactile_left_image": rng.integers(0, 255, (n, *cv.TACTILE_SHAPE), dtype=np.uint8),
        "6Dpose": rng.normal(size=(n, 7)).astype(np.float32),
    }
    arrays = {k: v[: (rows or {}).get(k, n)] for k, v in arrays.items()}
    root = zarr.open_group(str(dataset / "replay_buffer.zarr"), mode="w", zarr_format=2)
    lz4 = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    data = root.require_group("data")
    chunks = {"tactile_left_image": (image_chunk, 240, 320, 3), "6Dpose": (max(n, 1), 7)}
    for key, arr in arrays.items():
        created = data.create_array(
            key, shape=arr.shape, dtype=arr.dtype, chunks=chunks[key], compressors=lz4
        )
        if len(arr):
            created[:] = arr
    ends = np.cumsum(lengths).astype(np.int64)
    root.require_group("meta").create_array("episode_ends", data=ends, compressors=None)
    return arrays
