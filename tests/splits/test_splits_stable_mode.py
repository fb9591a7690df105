"""`stable` mode: an episode's side depends only on (seed, uuid), and the ratio lands close."""

from __future__ import annotations

import uuid as uuidlib

from hypothesis import given, settings
from hypothesis import strategies as st

from unit_collect.core.splits import EpisodeRecord, SplitConfig, split_records, stable_unit_interval


def _records(uuids: list[str]) -> list[EpisodeRecord]:
    return [EpisodeRecord(i, u) for i, u in enumerate(uuids)]


def _side_map(split) -> dict[str, str]:
    return {u: side for side in ("train", "val", "test") for u in getattr(split, side)}


@settings(max_examples=25, deadline=None)
@given(
    uuids=st.lists(st.uuids().map(str), min_size=2, max_size=80, unique=True),
    n_old=st.integers(1, 40),
    seed=st.integers(0, 10_000),
    val=st.floats(0.05, 0.5),
    order=st.randoms(use_true_random=False),
)
def test_recording_more_never_moves_an_existing_episode(uuids, n_old, seed, val, order) -> None:
    old = uuids[: min(n_old, len(uuids) - 1)]
    cfg = SplitConfig(mode="stable", val_ratio=val, test_ratio=0.1, seed=seed)
    before = _side_map(split_records(_records(old), cfg))
    grown = list(uuids)
    order.shuffle(grown)  # store order does not matter either
    after = _side_map(split_records(_records(grown), cfg))
    assert all(after[u] == side for u, side in before.items())


def test_ratio_close_to_requested_on_many_uuids() -> None:
    uuids = [str(uuidlib.UUID(int=i * 7919 + 13)) for i in range(5000)]
    split = split_records(_records(uuids), SplitConfig(mode="stable", val_ratio=0.1, test_ratio=0.2, seed=42))
    # binomial std for 5000 draws at p=0.1 is ~21 episodes (0.4 %); allow 4 std
    assert abs(len(split.val) / 5000 - 0.1) < 0.017
    assert abs(len(split.test) / 5000 - 0.2) < 0.023
    assert len(split.train) + len(split.val) + len(split.test) == 5000


def test_seed_changes_the_assignment_and_hash_is_in_unit_interval() -> None:
    values = [stable_unit_interval(s, "abc") for s in range(50)]
    assert all(0.0 <= v < 1.0 for v in values) and len(set(values)) == 50
    uuids = [f"ep{i}" for i in range(200)]
    a = split_records(_records(uuids), SplitConfig(mode="stable", val_ratio=0.3, seed=1))
    b = split_records(_records(uuids), SplitConfig(mode="stable", val_ratio=0.3, seed=2))
    assert a.val != b.val


def test_groups_hash_the_group_key() -> None:
    recs = [EpisodeRecord(i, f"ep{i}", group=f"session-{i // 4}") for i in range(80)]
    split = split_records(recs, SplitConfig(mode="stable", val_ratio=0.3, seed=5, group_by="session"))
    sides = _side_map(split)
    for r in recs:
        expect_val = stable_unit_interval(5, r.group) < 0.3
        assert (sides[r.uuid] == "val") == expect_val


def test_max_train_episodes_in_stable_mode() -> None:
    uuids = [f"ep{i}" for i in range(60)]
    split = split_records(_records(uuids), SplitConfig(mode="stable", val_ratio=0.2, max_train_episodes=10))
    assert len(split.train) == 10
    assert len(split.excluded) == 60 - 10 - len(split.val)
