"""The frozen split: validation, digest, refusal of leaks and bad ratios."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from unit_collect.core.splits import (
    EpisodeRecord,
    SavedSplit,
    SplitConfig,
    SplitError,
    SplitLeakError,
    split_records,
)


def _split() -> SavedSplit:
    return split_records([EpisodeRecord(i, f"u{i}") for i in range(10)], SplitConfig(val_ratio=0.2, seed=0))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"val_ratio": 1.0}, "val_ratio must be in"),
        ({"val_ratio": -0.1}, "val_ratio must be in"),
        ({"test_ratio": 1.5}, "test_ratio must be in"),
        ({"val_ratio": float("nan")}, "val_ratio must be in"),
        ({"val_ratio": 0.6, "test_ratio": 0.4}, "must be below 1"),
        ({"mode": "random"}, "mode"),
        ({"max_train_episodes": 0}, "max_train_episodes"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_config_is_refused_with_a_clear_message(kwargs: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        SplitConfig(**kwargs)


def test_digest_round_trip_and_tamper_detection() -> None:
    split = _split()
    data = split.model_dump(mode="json")
    again = SavedSplit.from_attrs(data)
    assert again == split and again.digest == split.digest
    # the digest ignores the creation time but covers the sides
    assert (
        split.model_copy(update={"created": split.created.replace(year=2000)}).content_digest()
        == split.digest
    )
    moved = dict(data, train=data["train"][1:], val=[*data["val"], data["train"][0]])
    with pytest.raises(SplitError, match="does not match its digest"):
        SavedSplit.from_attrs(moved)
    with pytest.raises(SplitError, match="not a valid split"):
        SavedSplit.from_attrs({"mode": "unit"})


def test_an_episode_on_two_sides_is_refused() -> None:
    data = _split().model_dump(mode="json")
    data["val"].append(data["train"][0])
    with pytest.raises(SplitLeakError, match="on both train and val"):
        SavedSplit.model_validate(data)


def test_duplicate_uuids_in_a_store_are_refused() -> None:
    recs = [EpisodeRecord(0, "a"), EpisodeRecord(1, "b"), EpisodeRecord(2, "a")]
    with pytest.raises(SplitLeakError, match="episodes 0 and 2 share uuid a"):
        split_records(recs, SplitConfig())


def test_side_lookup() -> None:
    split = _split()
    assert split.side("val") == split.val
    with pytest.raises(SplitError, match="unknown split side"):
        split.side("validation")  # type: ignore[arg-type]
