"""The leakage audit on real stores: re-recorded frames across sides are found, distinct ones are not."""

from __future__ import annotations

import numpy as np
from splits_helpers import gel_frames

from unit_collect.core.splits import SplitConfig, audit_leakage, make_split, unit_val_mask
from unit_collect.core.store import EpisodeStore


def test_a_rerecorded_episode_on_the_other_side_is_reported(make_store) -> None:
    n, cfg = 6, SplitConfig(val_ratio=0.34, seed=42)
    val = np.nonzero(unit_val_mask(n, cfg.val_ratio, cfg.seed))[0].tolist()
    train = [i for i in range(n) if i not in val]
    images = {i: gel_frames(5, seed=i) for i in range(n)}
    noise = np.random.default_rng(7).integers(-2, 3, images[train[0]].shape)
    images[val[0]] = np.clip(images[train[0]] + noise, 0, 255).astype(np.uint8)  # the same presses again
    path = make_store(n, 5, images=images)
    with EpisodeStore.open(path) as store:
        report = audit_leakage(store, make_split(store, cfg))
    assert not report.clean and report.key == "tactile_image"
    assert report.frames_compared == n * 5 and report.frames_without_contact == 0
    assert {(p.episode_a, p.episode_b) for p in report.pairs} == {(train[0], val[0])}
    assert report.episode_pairs == 1 and report.pairs_by_sides == {"train/val": report.n_pairs}
    same = {p.frame_a for p in report.pairs if p.frame_a == p.frame_b}
    assert same == set(range(5))  # every re-recorded frame matches its copy ...
    # ... closest first; neighbouring frames of a slow press (4 px apart) may match as well
    assert report.pairs[0].frame_a == report.pairs[0].frame_b and report.pairs[0].distance < 0.1
    assert all(abs(p.frame_a - p.frame_b) <= 1 for p in report.pairs)


def test_distinct_episodes_are_clean_and_blank_frames_are_not_compared(make_store) -> None:
    images = {i: gel_frames(6, seed=10 + i, contact=i != 5) for i in range(6)}  # episode 5: no contact
    path = make_store(6, 6, images=images)
    with EpisodeStore.open(path) as store:
        split = make_split(store, SplitConfig(val_ratio=0.5, seed=0))
        report = audit_leakage(store, split, max_frames=12)
    assert report.clean and report.pairs == []
    assert report.frames_compared == 12  # 2 per episode
    assert report.frames_without_contact >= 2  # episode 5's frames match the background
