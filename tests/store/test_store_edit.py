"""Editing a store: discard, soft delete, trim, relabel, compact and merge."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr
from store_helpers import check_episode, episode_arrays

from unit_collect.core import conventions as cv
from unit_collect.core.store import EpisodeMeta, EpisodeStore, IncompatibleStoreError, NotAStoreError


def test_discard_last_removes_data_and_record(filled) -> None:
    store = filled(3, 4)
    gone = store.discard_last()
    assert gone.extra == {"episode": 1}
    assert store.n_episodes == 1 and store.n_frames == 3
    root = zarr.open_group(str(store.zarr_path), mode="r")
    assert list(root["meta/episode_ends"][:]) == [3] and root["data/tactile_image"].shape[0] == 3
    store.add_episode(episode_arrays(7, 2))
    check_episode(store, 1, 7, 2)
    assert store.verify().ok


def test_soft_delete_is_reversible_and_hidden_from_active(filled, dataset: Path) -> None:
    store = filled(2, 2, 2)
    store.delete([0, store.episode_meta(2).uuid])
    store.relabel(1, status="rejected", notes="slipped")
    assert store.active_episodes() == []
    store.undelete(0)
    assert store.active_episodes() == [0]
    assert store.n_frames == 6  # data stays until compact
    store.close()
    reopened = EpisodeStore.open(dataset)
    assert [m.deleted for m in reopened.episode_metas()] == [False, False, True]
    assert reopened.episode_meta(1).notes == "slipped"


def test_relabel_refuses_store_fields_and_bad_values(filled) -> None:
    store = filled(2)
    with pytest.raises(ValueError, match="managed by the store"):
        store.relabel(0, n_frames=99)
    with pytest.raises(ValueError, match="unknown metadata field"):
        store.relabel(0, colour="red")
    with pytest.raises(ValueError):
        store.relabel(0, status="great")
    assert store.relabel(0, object="ball", class_label=3).class_label == 3


def test_trim_then_compact_applies_it(filled) -> None:
    store = filled(10, 4, 3)
    store.trim(0, 2, 7)
    store.relabel(0, invalid_spans=[(0, 3), (6, 9)])
    assert store.episode_slice(0) == slice(2, 7) and store.episode_range(0) == slice(0, 10)
    with pytest.raises(ValueError, match="trim"):
        store.trim(1, 3, 9)
    store.delete(1)
    store.set_attr("split", {"train": [store.episode_meta(0).uuid]})
    uuids = [store.episode_meta(i).uuid for i in (0, 2)]
    assert store.compact() == 1
    assert store.n_episodes == 2 and store.n_frames == 8
    assert [m.uuid for m in store.episode_metas()] == uuids
    m0 = store.episode_meta(0)
    assert m0.trim is None and m0.n_frames == 5 and m0.invalid_spans == [(0, 1), (4, 5)]
    full = episode_arrays(0, 10)
    np.testing.assert_array_equal(store.read_range(cv.POSE6D_KEY, 0, 5), full[cv.POSE6D_KEY][2:7])
    np.testing.assert_array_equal(store.read_range(cv.TACTILE_KEY, 0, 5), full[cv.TACTILE_KEY][2:7])
    check_episode(store, 1, 2, 3)
    assert store.get_attr("split") == {"train": [uuids[0]]}
    assert store.verify().ok
    assert not list(store.path.glob("*.old")) and not list(store.path.glob("*.compacting"))


def test_compact_keeps_raw_streams_aligned(dataset: Path) -> None:
    store = EpisodeStore.create(dataset, durable=False)
    for e, n_raw in enumerate([5, 0, 7]):
        raw = {"mocap": {"t": np.arange(n_raw) + 100.0 * e}} if n_raw else None
        store.add_episode(episode_arrays(e, 2), raw=raw)
    store.delete(0)
    store.compact()
    assert store.raw("mocap", 0)["t"].size == 0
    np.testing.assert_array_equal(store.raw("mocap", 1)["t"], np.arange(7) + 200.0)
    assert list(zarr.open_group(str(store.zarr_path), mode="r")["raw/mocap/meta/episode_ends"][:]) == [0, 7]


def test_merge_appends_skips_duplicates_and_deleted(filled, tmp_path: Path) -> None:
    src = filled(3, 2, 4)
    src.delete(1)
    src.trim(2, 1, 3)
    src.close()
    dst = EpisodeStore.create(tmp_path / "dst", durable=False)
    dst.add_episode(episode_arrays(9, 2))
    report = dst.merge(src.path)
    assert report.added == [1, 2] and report.skipped_deleted == 1
    assert dst.episode_meta(1).uuid == EpisodeStore.open(src.path).episode_meta(0).uuid
    check_episode(dst, 1, 0, 3)
    np.testing.assert_array_equal(
        dst.read_range(cv.TIMESTAMP_KEY, 5, 7), episode_arrays(2, 4)[cv.TIMESTAMP_KEY][1:3]
    )
    again = dst.merge(src.path)
    assert again.added == [] and len(again.skipped_duplicates) == 2
    assert dst.verify().ok


def test_merge_refuses_incompatible_keys(filled, tmp_path: Path) -> None:
    src = filled(2)
    src.close()
    other = EpisodeStore.create(tmp_path / "other", durable=False)
    other.add_episode({"cam_top": np.zeros((2, 8, 8), np.float32), cv.TIMESTAMP_KEY: np.arange(2.0)})
    with pytest.raises(IncompatibleStoreError, match="differ"):
        other.merge(src.path)
    assert other.n_episodes == 1 and other.verify().ok


def test_merge_into_itself_is_refused(filled) -> None:
    store = filled(1)
    with pytest.raises(Exception, match="itself"):
        store.merge(store.path)


def test_first_episode_defines_keys_even_after_a_dropped_write(dataset: Path) -> None:
    store = EpisodeStore.create(dataset, durable=False)
    with pytest.raises(KeyError), store.begin_episode() as ep:
        ep.append({"cam_a": np.zeros((4,), np.float32)})
        ep.flush()
        raise KeyError("stop")
    # The aborted episode left an empty array behind; a different key set is still allowed.
    store.add_episode({"cam_b": np.ones((3, 2), np.int16)}, EpisodeMeta(object="x"))
    assert store.keys == ["cam_b"] and store.verify().ok


def test_compact_interrupted_between_renames_is_undone(filled, dataset: Path) -> None:
    store = filled(3, 2)
    store.delete(0)
    store.close()
    zdir = dataset / "replay_buffer.zarr"
    # The state a crash leaves after compact() moved the store aside but before the new copy moved in.
    zdir.rename(dataset / "replay_buffer.zarr.old")
    (dataset / "replay_buffer.zarr.compacting").mkdir()
    with pytest.raises(NotAStoreError, match="mode='a' to restore"):
        EpisodeStore.open(dataset)
    with EpisodeStore.open(dataset, mode="a") as restored:
        assert restored.n_episodes == 2 and restored.verify().ok
    assert sorted(p.name for p in dataset.iterdir() if "zarr" in p.name) == ["replay_buffer.zarr"]


def test_merge_copies_raw_streams_and_long_episodes_in_blocks(dataset: Path, tmp_path: Path) -> None:
    src = EpisodeStore.create(dataset, durable=False)
    n = 150  # more than one copy block
    arrays = {
        cv.POSE6D_KEY: np.arange(n * 7, dtype=np.float32).reshape(n, 7),
        cv.TIMESTAMP_KEY: np.arange(n) / 10,
    }
    src.add_episode(arrays, raw={"mocap": {"t": np.arange(500) / 240, "valid": np.ones(500, bool)}})
    with src.begin_episode() as ep:
        ep.append({cv.POSE6D_KEY: np.ones(7, np.float32), cv.TIMESTAMP_KEY: 99.0})
        ep.extend_raw("mocap", {"t": np.array([1.0, 2.0]), "valid": np.array([True, False])})
    src.close()
    dst = EpisodeStore.create(tmp_path / "dst", durable=False)
    assert dst.merge(dataset).added == [0, 1]
    np.testing.assert_array_equal(dst.episode(0)[cv.POSE6D_KEY], arrays[cv.POSE6D_KEY])
    np.testing.assert_allclose(dst.raw("mocap", 0)["t"], np.arange(500) / 240)
    assert list(dst.raw("mocap", 1)["valid"]) == [True, False]
    assert dst.episode_meta(0).rate_hz == pytest.approx(10.0) and dst.verify().ok
