"""Stores written by the UniT / diffusion_policy code (plain zarr, no metadata) open without complaint."""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from store_helpers import episode_arrays, write_plain_store

from unit_collect.core import conventions as cv
from unit_collect.core.store import CorruptStoreError, EpisodeStore, FrameError


def _uuids(dataset: Path) -> list[str]:
    with EpisodeStore.open(dataset) as store:
        return [m.uuid for m in store.episode_metas()]


def _snapshot(path: Path) -> dict[str, float]:
    return {str(p): p.stat().st_mtime_ns for p in path.rglob("*")}


def test_unit_store_opens_read_only_without_complaint(tmp_path: Path, caplog) -> None:
    arrays = write_plain_store(tmp_path, [10, 7, 3])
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
    # uuids are stable across opens (a "stable" split must not move).
    assert EpisodeStore.open(tmp_path).episode_meta(2).uuid == store.episode_meta(2).uuid


def test_unit_store_can_be_extended_in_append_mode(tmp_path: Path) -> None:
    write_plain_store(tmp_path, [4, 4])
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


def test_unit_store_merge_keeps_its_uuids_so_a_rerun_copies_nothing(tmp_path: Path) -> None:
    arrays = write_plain_store(tmp_path / "unit", [3, 0, 2])  # diffusion_policy allows empty episodes
    dst = EpisodeStore.create(tmp_path / "ours", durable=False)
    report = dst.merge(tmp_path / "unit")
    assert report.added == [0, 1] and report.skipped_empty == 1
    np.testing.assert_array_equal(dst.read_range("6Dpose", 3, 5), arrays["6Dpose"][3:5])
    assert dst.episode_meta(1).extra == {
        "merged_from": str(tmp_path / "unit" / "replay_buffer.zarr"),
        "source_index": 2,
    }
    source = _uuids(tmp_path / "unit")
    assert [m.uuid for m in dst.episode_metas()] == [source[0], source[2]]
    again = dst.merge(tmp_path / "unit")
    assert again.added == [] and again.skipped_duplicates == [source[0], source[2]] and dst.n_episodes == 2
    shutil.copytree(tmp_path / "unit", tmp_path / "copy")  # `cp -r`: the same episodes
    assert dst.merge(tmp_path / "copy").added == [] and dst.n_episodes == 2 and dst.verify().ok


def test_plain_store_uuids_follow_content_not_position(tmp_path: Path) -> None:
    lengths = [5, 0, 4, 0, 3]
    write_plain_store(tmp_path / "a", lengths)
    uuids = _uuids(tmp_path / "a")
    assert len(set(uuids)) == 5  # empty episodes too are told apart
    shutil.copytree(tmp_path / "a", tmp_path / "copy")
    assert _uuids(tmp_path / "copy") == uuids
    # The same frames chunked and compressed differently are the same episodes ...
    write_plain_store(tmp_path / "rechunked", lengths, image_chunk=1)
    assert _uuids(tmp_path / "rechunked") == uuids
    # ... other frames at the same positions are not (positional uuids collided across stores).
    write_plain_store(tmp_path / "b", lengths, seed=4)
    assert not set(_uuids(tmp_path / "b")) & set(uuids)
    # Episodes appended by other code leave the earlier episodes' uuids alone.
    root = zarr.open_group(str(tmp_path / "a" / "replay_buffer.zarr"), mode="r+")
    for key in ("tactile_left_image", "6Dpose"):
        root[f"data/{key}"].append(root[f"data/{key}"][:2])
    ends = root["meta/episode_ends"]
    ends.append(np.array([ends[-1] + 2]))
    grown = _uuids(tmp_path / "a")
    assert grown[:5] == uuids and len(set(grown)) == 6


def _rebuild(src: Path, dst: Path, order: list[int]) -> None:
    """A plain store holding episodes ``order`` of ``src`` (same frames, other positions)."""
    root = zarr.open_group(str(src / "replay_buffer.zarr"), mode="r")
    ends = root["meta/episode_ends"][:]
    starts = np.concatenate([[0], ends[:-1]])
    out = zarr.open_group(str(dst / "replay_buffer.zarr"), mode="w", zarr_format=2)
    for key in ("tactile_left_image", "6Dpose"):
        rows = np.concatenate([root[f"data/{key}"][starts[i] : ends[i]] for i in order])
        out.create_array(f"data/{key}", data=rows, chunks=(4, *rows.shape[1:]))
    new_ends = np.cumsum([ends[i] - starts[i] for i in order]).astype(np.int64)
    out.create_array("meta/episode_ends", data=new_ends)


def test_the_same_episode_keeps_its_uuid_in_another_store_and_order(tmp_path: Path) -> None:
    write_plain_store(tmp_path / "a", [5, 4, 3, 6])
    uuids = _uuids(tmp_path / "a")
    _rebuild(tmp_path / "a", tmp_path / "subset", [3, 1])  # e.g. a filtered re-export of the store
    assert _uuids(tmp_path / "subset") == [uuids[3], uuids[1]]
    dst = EpisodeStore.create(tmp_path / "ours", durable=False)
    assert dst.merge(tmp_path / "subset").added == [0, 1]
    report = dst.merge(tmp_path / "a")  # only the two episodes the subset lacked are new
    assert report.added == [2, 3] and sorted(report.skipped_duplicates) == sorted([uuids[1], uuids[3]])
    # Identical episodes inside one store still get distinct uuids.
    _rebuild(tmp_path / "a", tmp_path / "twice", [2, 2, 0])
    twice = _uuids(tmp_path / "twice")
    assert twice[0] == uuids[2] and len(set(twice)) == 3 and twice[2] == uuids[0]


def test_short_array_is_an_error_on_read_and_merge_never_zeros(tmp_path: Path, caplog) -> None:
    arrays = write_plain_store(tmp_path / "short", [10, 10], rows={"6Dpose": 15})
    with caplog.at_level(logging.WARNING), EpisodeStore.open(tmp_path / "short") as store:
        assert store.n_episodes == 2 and store.n_frames == 20  # still listed
        np.testing.assert_array_equal(store.episode(0)["6Dpose"], arrays["6Dpose"][:10])
        message = r"data/6Dpose has 15 rows but meta/episode_ends says 20"
        with pytest.raises(CorruptStoreError, match=message):
            store.episode(1)
        with pytest.raises(CorruptStoreError, match=message):
            store.read_frames("6Dpose", [3, 15])
        with pytest.raises(CorruptStoreError, match=message):
            store.read_range("6Dpose", 12, 16)
        assert store.read_frames("tactile_left_image", [19]).shape == (1, *cv.TACTILE_SHAPE)
        assert not store.verify().ok
    assert "data/6Dpose has 15 rows" in caplog.text
    dst = EpisodeStore.create(tmp_path / "ours", durable=False)
    with pytest.raises(CorruptStoreError, match=r"data/6Dpose has 15 rows, meta/episode_ends says 20"):
        dst.merge(tmp_path / "short")
    assert dst.n_episodes == 0 and dst.verify().ok


def test_empty_plain_store_keeps_its_declared_arrays(tmp_path: Path) -> None:
    write_plain_store(tmp_path / "empty", [])
    with EpisodeStore.open(tmp_path / "empty", mode="a") as store:
        assert store.required_keys == ["6Dpose", "tactile_left_image"]
        with pytest.raises(FrameError, match=r"unknown key\(s\) \['tactile_image'\].*declared"):
            store.add_episode({"tactile_image": np.zeros((2, *cv.TACTILE_SHAPE), np.uint8)})
        with (
            pytest.raises(FrameError, match=r"'6Dpose' has shape \(3,\), expected \(7,\)"),
            store.begin_episode() as ep,
        ):
            ep.append({"tactile_left_image": np.zeros(cv.TACTILE_SHAPE, np.uint8), "6Dpose": np.zeros(3)})
        assert store.keys == ["6Dpose", "tactile_left_image"] and store.n_episodes == 0
        new = episode_arrays(0, 2)
        store.add_episode({"tactile_left_image": new[cv.TACTILE_KEY], "6Dpose": new[cv.POSE6D_KEY]})
    with EpisodeStore.open(tmp_path / "empty") as store:
        assert store.keys == ["6Dpose", "tactile_left_image"] and store.n_frames == 2 and store.verify().ok
    assert EpisodeStore.create(tmp_path / "ours", durable=False).required_keys is None


def test_a_damaged_chunk_does_not_stop_uuids_or_verify(tmp_path: Path) -> None:
    write_plain_store(tmp_path / "unit", [4, 4, 4])
    (tmp_path / "unit" / "replay_buffer.zarr" / "data" / "tactile_left_image" / "0.0.0.0").write_bytes(
        b"junk"
    )
    with EpisodeStore.open(tmp_path / "unit") as store:
        assert len({m.uuid for m in store.episode_metas()}) == 3
        report = store.verify()
        assert not report.ok and "data/tactile_left_image/0.0.0.0" in report.summary()
        with pytest.raises(CorruptStoreError, match=r"cannot decode chunk data/tactile_left_image/0\.0"):
            store.episode(0)


def test_episodes_that_start_and_end_alike_but_differ_inside_are_both_merged(tmp_path: Path) -> None:
    """Two policy episodes from the home pose back to it: same length, same first and last frame of
    every key, other qpos in between. They are different episodes, so merge must copy both."""
    for name, middle in (("home_a", 1.0), ("home_b", 2.0)):
        root = zarr.open_group(str(tmp_path / name / "replay_buffer.zarr"), mode="w", zarr_format=2)
        qpos = np.zeros((20, 7), np.float32)
        qpos[5:15] = middle
        root.require_group("data").create_array("qpos", data=qpos, chunks=(20, 7))
        root.require_group("meta").create_array("episode_ends", data=np.array([20], np.int64))
    assert _uuids(tmp_path / "home_a") != _uuids(tmp_path / "home_b")
    dst = EpisodeStore.create(tmp_path / "merged", durable=False)
    assert dst.merge(tmp_path / "home_a").added == [0]
    assert dst.merge(tmp_path / "home_b").added == [1]
    np.testing.assert_array_equal(dst.read_range("qpos", 20, 40)[10], np.full(7, 2.0, np.float32))
