"""Deterministic episodes for the store tests: each value encodes (episode, frame) so reads can be checked."""

from __future__ import annotations

import numpy as np

from unit_collect import conventions as cv
from unit_collect.store import EpisodeStore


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
