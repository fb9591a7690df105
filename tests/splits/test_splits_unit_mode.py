"""`unit` mode against diffusion_policy's protocol, restated independently here."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from unit_collect.core.splits import (
    EpisodeRecord,
    SplitConfig,
    SplitError,
    split_records,
    unit_downsample_mask,
    unit_val_mask,
)


def _reference_val_indices(n: int, ratio: float, seed: int) -> list[int]:
    """The protocol of reference.md section 3, written out step by step."""
    if ratio <= 0:
        return []
    n_val = round(n * ratio)
    n_val = max(1, n_val)
    n_val = min(n_val, n - 1)
    return sorted(np.random.default_rng(seed).choice(n, size=n_val, replace=False).tolist())


# Known cases (numpy's default_rng PCG64 stream; computed once by hand with numpy 2.x).
@pytest.mark.parametrize(
    ("n", "ratio", "seed", "expected"),
    [
        (10, 0.1, 42, [0]),
        (20, 0.1, 42, [1, 15]),
        (7, 0.3, 0, [4, 5]),
        (2, 0.5, 1, [0]),
        (5, 0.9, 3, [0, 1, 3, 4]),  # capped at n - 1: one training episode stays
        (100, 0.1, 42, [8, 9, 19, 41, 60, 68, 71, 82, 94, 96]),
    ],
)
def test_known_validation_episodes(n: int, ratio: float, seed: int, expected: list[int]) -> None:
    assert np.nonzero(unit_val_mask(n, ratio, seed))[0].tolist() == expected


def test_python_rounding_and_edges() -> None:
    assert unit_val_mask(25, 0.1, 0).sum() == 2  # round(2.5) == 2 (banker's rounding, as in Python)
    assert unit_val_mask(15, 0.1, 0).sum() == 2  # round(1.5) == 2
    assert unit_val_mask(30, 0.01, 0).sum() == 1  # at least one validation episode
    assert unit_val_mask(1, 0.5, 0).sum() == 0  # and at least one training episode
    assert unit_val_mask(10, 0.0, 0).sum() == 0  # ratio 0: representation training uses every frame
    assert unit_val_mask(0, 0.1, 0).shape == (0,)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 300), ratio=st.floats(0.001, 0.99), seed=st.integers(0, 2**31))
def test_matches_restatement(n: int, ratio: float, seed: int) -> None:
    assert np.nonzero(unit_val_mask(n, ratio, seed))[0].tolist() == _reference_val_indices(n, ratio, seed)


def test_downsample_keeps_a_seeded_choice_of_the_true_entries() -> None:
    mask = np.ones(10, dtype=bool)
    mask[[2, 5]] = False
    out = unit_downsample_mask(mask, 3, 42)
    assert np.nonzero(out)[0].tolist() == [0, 7, 9]  # true positions [0,1,3,4,6,7,8,9] picked by rng [0,5,7]
    assert unit_downsample_mask(mask, None, 42).tolist() == mask.tolist()
    assert unit_downsample_mask(mask, 8, 42).tolist() == mask.tolist()


def _records(n: int, groups: list[str] | None = None) -> list[EpisodeRecord]:
    return [EpisodeRecord(i, f"uuid-{i:03d}", groups[i] if groups else None) for i in range(n)]


def test_seed_42_nine_to_one_is_the_paper_protocol() -> None:
    n = 50
    split = split_records(_records(n), SplitConfig(mode="unit", val_ratio=0.1, seed=42))
    val_idx = [int(u.split("-")[1]) for u in split.val]
    assert val_idx == _reference_val_indices(n, 0.1, 42)
    assert len(split.val) == 5 and len(split.train) == 45 and split.test == []
    assert split.digest == split.content_digest()


def test_test_side_keeps_validation_identical() -> None:
    recs = _records(40)
    plain = split_records(recs, SplitConfig(val_ratio=0.1, seed=7))
    with_test = split_records(recs, SplitConfig(val_ratio=0.1, test_ratio=0.2, seed=7))
    assert with_test.val == plain.val
    assert len(with_test.test) == 8 and len(with_test.train) == 28
    assert set(with_test.train) | set(with_test.test) == set(plain.train)


def test_groups_stay_on_one_side_and_follow_the_unit_protocol_over_groups() -> None:
    groups = [f"obj{i % 7}" for i in range(35)]
    split = split_records(_records(35, groups), SplitConfig(val_ratio=0.3, seed=3, group_by="object"))
    side_of_group: dict[str, str] = {}
    for side in ("train", "val", "test"):
        for uuid in getattr(split, side):
            g = groups[int(uuid.split("-")[1])]
            assert side_of_group.setdefault(g, side) == side
    val_groups = sorted(int(g[3:]) for g, s in side_of_group.items() if s == "val")
    assert val_groups == _reference_val_indices(7, 0.3, 3)  # groups in first-appearance order obj0..obj6


def test_max_train_episodes_excludes_the_rest() -> None:
    split = split_records(_records(20), SplitConfig(val_ratio=0.1, seed=42, max_train_episodes=5))
    assert len(split.train) == 5 and len(split.val) == 2
    dropped = [e for e in split.excluded if e.reason == "max_train_episodes"]
    assert len(dropped) == 13


def test_excluded_episodes_are_listed_and_on_no_side() -> None:
    recs = _records(10)
    recs[3] = EpisodeRecord(3, "uuid-003", excluded="deleted")
    recs[6] = EpisodeRecord(6, "uuid-006", excluded="rejected")
    split = split_records(recs, SplitConfig(val_ratio=0.2, seed=1))
    assert [(e.index, e.reason) for e in split.excluded] == [(3, "deleted"), (6, "rejected")]
    on_sides = split.train + split.val + split.test
    assert "uuid-003" not in on_sides and "uuid-006" not in on_sides and len(on_sides) == 8
    # unit mode runs over the 8 eligible episodes, in store order
    eligible = [r.uuid for r in recs if r.excluded is None]
    assert split.val == [eligible[i] for i in _reference_val_indices(8, 0.2, 1)]


def test_errors() -> None:
    with pytest.raises(SplitError, match="no episode to split"):
        split_records([], SplitConfig())
    with pytest.raises(SplitError, match="too few"):
        split_records(_records(2), SplitConfig(val_ratio=0.4, test_ratio=0.4))
    with pytest.raises(SplitError, match="no value for 'object'"):
        split_records(_records(3, ["a", "", "b"]), SplitConfig(group_by="object"))
