"""Stores written by the UniT / diffusion_policy code (plain zarr, no metadata) open without complaint."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr
from store_helpers import episode_arrays

from unit_collect import conventions as cv
from unit_collect.store import EpisodeStore


def _write_unit_style(dataset: Path, lengths: list[int]) -> dict[str, np.ndarray]:
    """A replay buffer as diffusion_policy's ReplayBuffer writes one: lz4, multi-frame chunks, no attrs."""
    rng = np.random.default_rng(3)
    n = sum(lengths)
    arrays = {
        "tactile_left_image": rng.integers(0, 255, (n, *cv.TACTILE_SHAPE), dtype=np.uint8),
        "6Dpose": rng.normal(size=(n, 7)).astype(np.float32),
    }
    root = zarr.open_group(str(dataset / "replay_buffer.zarr"), mode="w", zarr_format=2)
    lz4 = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    data = root.require_group("data")
    data.create_array(
        "tactile_left_image", data=arrays["tactile_left_image"], chunks=(8, 240, 320, 3), compressors=lz4
    )
    data.create_array("6Dpose", data=arrays["6Dpose"], chunks=(n, 7), compressors=lz4)
    ends = np.cumsum(lengths).astype(np.int64)
    root.require_group("meta").create_array("episode_ends", data=ends, compressors=None)
    return arrays


def _snapshot(path: Path) -> dict[str, float]:
    return {str(p): p.stat().st_mtime_ns for p in path.rglob("*")}


def test_unit_store_opens_read_only_without_complaint(tmp_path: Path, caplog) -> None:
    arrays = _write_unit_style(tmp_path, [10, 7, 3])
    before = _snapshot(tmp_path)
    with caplog.at_level(logging.WARNING):
        store = EpisodeStore.open(tmp_path)
        assert not store.is_native and store.conventions is None
        assert store.n_episodes == 3 and store.n_frames == 20 and store.active_episodes() == [0, 1, 2]
        assert store.keys == ["6Dpose", "tactile_left_image"]
        assert store.episode_meta(1).n_frames == 7
        np.testing.assert_array_equal(store.episode(1)["6Dpose"], arrays["6Dpose"][10:17])
        idx = [19, 0, 9, 10, 10]
        np.testing.assert_array_equal(
            store.read_frames("tactile_left_image", idx), arrays["tactile_left_image"][idx]
        )
        report = store.verify()
        assert report.ok and not report.problems, report.summary()
        assert "plain replay buffer" in store.info().summary()
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert _snapshot(tmp_path) == before  # reading wrote nothing, not even a lock file
    # Positional uuids are stable across opens (a "stable" split must not move).
    assert EpisodeStore.open(tmp_path).episode_meta(2).uuid == store.episode_meta(2).uuid


def test_unit_store_can_be_extended_in_append_mode(tmp_path: Path) -> None:
    _write_unit_style(tmp_path, [4, 4])
    with EpisodeStore.open(tmp_path, mode="a") as store:
        new = episode_arrays(0, 3)
        store.add_episode({"tactile_left_image": new[cv.TACTILE_KEY], "6Dpose": new[cv.POSE6D_KEY]})
        assert store.n_episodes == 3 and store.verify().ok
    root = zarr.open_group(str(tmp_path / "replay_buffer.zarr"), mode="r")
    assert list(root["meta/episode_ends"][:]) == [4, 8, 11]
    assert root["data/6Dpose"].shape[0] == 11
    assert EpisodeStore.open(tmp_path).is_native  # now carries our episode records


def test_episodes_appended_by_other_code_are_adopted(filled, dataset: Path) -> None:
    store = filled(3)
    store.close()
    # Another tool appends one episode the replay-buffer way: data first, then episode_ends.
    root = zarr.open_group(str(dataset / "replay_buffer.zarr"), mode="r+")
    extra = episode_arrays(1, 2)
    for key, arr in extra.items():
        z = root[f"data/{key}"]
        z.resize((5, *z.shape[1:]))
        z[3:5] = arr
    ends = root["meta/episode_ends"]
    ends.resize((2,))
    ends[1] = 5
    reader = EpisodeStore.open(dataset)
    assert reader.n_episodes == 2 and reader.episode_meta(1).n_frames == 2
    assert reader.verify().ok


@pytest.mark.parametrize("mode", ["r", "a"])
def test_zarr_path_itself_is_accepted(filled, dataset: Path, mode: str) -> None:
    filled(2).close()
    with EpisodeStore.open(dataset / "replay_buffer.zarr", mode=mode) as store:  # type: ignore[arg-type]
        assert store.path == dataset and store.n_frames == 2
    assert not os.path.exists(dataset / "replay_buffer.zarr" / ".unit_collect.lock")


def test_unit_store_merges_into_ours_with_fresh_uuids(tmp_path: Path) -> None:
    arrays = _write_unit_style(tmp_path / "unit", [3, 0, 2])  # diffusion_policy allows empty episodes
    dst = EpisodeStore.create(tmp_path / "ours", durable=False)
    report = dst.merge(tmp_path / "unit")
    assert report.added == [0, 1] and report.skipped_empty == 1
    np.testing.assert_array_equal(dst.read_range("6Dpose", 3, 5), arrays["6Dpose"][3:5])
    assert dst.episode_meta(1).extra == {
        "merged_from": str(tmp_path / "unit" / "replay_buffer.zarr"),
        "source_index": 2,
    }
    again = dst.merge(tmp_path / "unit")  # positional uuids mean nothing across stores: copied again
    assert len(again.added) == 2 and dst.n_episodes == 4
