"""Splits of real stores: freezing into the root attributes, exclusions, groups, growth, UniT stores."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

from unit_collect.core.splits import (
    SPLIT_ATTR,
    NoSavedSplit,
    SplitConfig,
    SplitError,
    SplitLeakError,
    check_ranges_disjoint,
    load_split,
    make_split,
    save_split,
    split_indices,
    unit_val_mask,
)
from unit_collect.core.store import EpisodeMeta, EpisodeStore, ReadOnlyStoreError


def test_saved_split_round_trips_and_is_plain_json(make_store) -> None:
    path = make_store(10)
    with EpisodeStore.open(path, mode="a") as store:
        split = make_split(store, SplitConfig(val_ratio=0.2, test_ratio=0.1, seed=42))
        save_split(store, split)
        uuids = [m.uuid for m in store.episode_metas()]
    with EpisodeStore.open(path) as store:
        again = load_split(store)
        indices = split_indices(store, again)
    assert again == split and again.digest == split.content_digest()
    assert indices["val"] == np.nonzero(unit_val_mask(10, 0.2, 42))[0].tolist()
    assert sorted(indices["train"] + indices["val"] + indices["test"]) == list(range(10))
    # readable without our code: the split sits in the root .zattrs as JSON with uuids per side
    attrs = json.loads((path / "replay_buffer.zarr" / ".zattrs").read_text())
    assert [uuids[i] for i in indices["val"]] == attrs[SPLIT_ATTR]["val"]


def test_no_saved_split_and_tampered_split_are_clear_errors(make_store) -> None:
    path = make_store(4)
    with EpisodeStore.open(path, mode="a") as store:
        with pytest.raises(NoSavedSplit, match="unit-collect split"):
            load_split(store)
        save_split(store, make_split(store, SplitConfig(val_ratio=0.25)))
        data = store.get_attr(SPLIT_ATTR)
        data["train"], data["val"] = data["val"], data["train"]
        store.set_attr(SPLIT_ATTR, data)
        with pytest.raises(SplitError, match="does not match its digest"):
            load_split(store)


def test_deleted_and_rejected_episodes_are_excluded_and_listed(make_store) -> None:
    path = make_store(8)
    with EpisodeStore.open(path, mode="a") as store:
        store.delete(2)
        store.relabel(5, status="rejected")
        split = make_split(store, SplitConfig(val_ratio=0.3, seed=1))
    assert [(e.index, e.reason) for e in split.excluded] == [(2, "deleted"), (5, "rejected")]
    eligible = [0, 1, 3, 4, 6, 7]
    with EpisodeStore.open(path) as store:
        indices = split_indices(store, split)
    assert indices["val"] == [eligible[i] for i in np.nonzero(unit_val_mask(6, 0.3, 1))[0]]
    assert 2 not in indices["train"] + indices["val"] and 5 not in indices["train"] + indices["val"]


@pytest.mark.parametrize("group_by", ["object", "session", "surface"])  # surface is a key of `extra`
def test_group_by_keeps_each_group_on_one_side(make_store, group_by: str) -> None:
    objects = ["ball", "key", "ball", "cube", "key", "ball", "cube", "key", "pin", "pin"]
    sessions = [f"day{i // 3}" for i in range(10)]
    path = make_store(10, objects=objects, sessions=sessions)
    with EpisodeStore.open(path) as store:
        for mode in ("unit", "stable"):
            split = make_split(store, SplitConfig(mode=mode, val_ratio=0.3, seed=3, group_by=group_by))
            value = {
                "object": objects,
                "session": sessions,
                "surface": [f"s{i % 2}" for i in range(10)],
            }[group_by]
            side_of_group: dict[str, str] = {}
            for side, idx in split_indices(store, split).items():
                for i in idx:
                    assert side_of_group.setdefault(value[i], side) == side, (mode, value[i])
            assert split.group_by == group_by


def test_group_by_errors(make_store) -> None:
    path = make_store(3)
    with EpisodeStore.open(path) as store:
        with pytest.raises(SplitError, match="no episode has that field"):
            make_split(store, SplitConfig(group_by="nosuch"))
        with pytest.raises(SplitError, match="have no value for 'session'"):
            make_split(store, SplitConfig(group_by="session"))
        with pytest.raises(SplitError, match="holds a list"):
            make_split(store, SplitConfig(group_by="tags"))


def test_stable_split_survives_recording_more_episodes(make_store) -> None:
    path = make_store(12)
    cfg = SplitConfig(mode="stable", val_ratio=0.3, test_ratio=0.2, seed=9)
    with EpisodeStore.open(path, mode="a") as store:
        before = make_split(store, cfg)
        for _ in range(12):
            store.add_episode({"6Dpose": np.zeros((5, 7), np.float32)}, EpisodeMeta())
        after = make_split(store, cfg)
    for side in ("train", "val", "test"):
        assert set(before.side(side)) <= set(after.side(side))


def test_split_indices_warns_about_episodes_gone_from_the_store(make_store, caplog) -> None:
    path = make_store(6)
    with EpisodeStore.open(path, mode="a") as store:
        split = make_split(store, SplitConfig(val_ratio=0.0))
        gone = store.discard_last()
        with caplog.at_level(logging.WARNING):
            indices = split_indices(store, split)
    assert indices["train"] == [0, 1, 2, 3, 4] and gone.uuid in split.train
    assert "no longer in the store" in caplog.text


def _write_unit_store(path: Path, lengths: list[int]) -> None:
    """A replay buffer as the UniT code writes it: plain zarr, no metadata, tactile_left_image."""
    root = zarr.open_group(str(path / "replay_buffer.zarr"), mode="w", zarr_format=2)
    n = sum(lengths)
    rng = np.random.default_rng(0)
    root.create_array("data/tactile_left_image", data=rng.integers(0, 255, (n, 240, 320, 3), dtype=np.uint8),
                      chunks=(1, 240, 320, 3))  # fmt: skip
    root.create_array("data/6Dpose", data=rng.normal(size=(n, 7)).astype(np.float32))
    root.create_array("meta/episode_ends", data=np.cumsum(lengths).astype(np.int64))


def test_unit_store_is_split_read_only_like_the_paper(tmp_path: Path) -> None:
    _write_unit_store(tmp_path / "unit", [3] * 10)
    with EpisodeStore.open(tmp_path / "unit") as store:
        split = make_split(store, SplitConfig(val_ratio=0.1, seed=42))
        assert split_indices(store, split)["val"] == np.nonzero(unit_val_mask(10, 0.1, 42))[0].tolist()
        with pytest.raises(ReadOnlyStoreError):
            save_split(store, split)
    with EpisodeStore.open(tmp_path / "unit") as store:  # synthesised uuids are stable across opens
        assert (
            make_split(store, SplitConfig(mode="stable", seed=1)).val
            == make_split(store, SplitConfig(mode="stable", seed=1)).val
        )


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 50), st.integers(1, 10), st.sampled_from(["train", "val"])), max_size=8)
)
def test_frame_range_check_matches_brute_force(items) -> None:
    ranges: dict[str, list[tuple[int, int, int]]] = {"train": [], "val": []}
    owner: dict[int, set[str]] = {}
    for ep, (start, length, side) in enumerate(items):
        ranges[side].append((start, start + length, ep))
        for f in range(start, start + length):
            owner.setdefault(f, set()).add(side)
    leaks = any(len(s) > 1 for s in owner.values())
    if leaks:
        with pytest.raises(SplitLeakError, match="overlap"):
            check_ranges_disjoint(ranges)
    else:
        check_ranges_disjoint(ranges)


def test_saving_a_split_into_a_unit_store_adds_only_the_split_key(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from unit_collect.app.cli import app

    dataset = tmp_path / "unit"
    _write_unit_store(dataset, [3] * 6)
    zattrs = dataset / "replay_buffer.zarr" / ".zattrs"
    before = json.loads(zattrs.read_text()) if zattrs.exists() else {}
    result = CliRunner().invoke(app, ["split", str(dataset), "--val-ratio", "0.34", "--json"])
    assert result.exit_code == 0, result.output
    after = json.loads(zattrs.read_text())
    assert (
        set(after) - set(before) == {SPLIT_ATTR} and "unit_collect" not in after and "episodes" not in after
    )
    with EpisodeStore.open(dataset) as store:  # still foreign; the derived uuids resolve the split
        assert not store.is_native and "plain replay buffer" in store.info().summary()
        indices = split_indices(store, load_split(store))
        assert (
            indices["val"]
            == json.loads(result.stdout)["val"]
            == np.nonzero(unit_val_mask(6, 0.34, 42))[0].tolist()
        )
        assert sorted(indices["train"] + indices["val"]) == list(range(6))
    assert not (dataset / ".unit_collect_writing.json").exists()
