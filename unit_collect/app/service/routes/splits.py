"""Episode-level splits of a dataset: preview, freeze (save into the store), view, leakage audit.

The splits module speaks to command-line users (``--group-by``, ``unit-collect split``); its messages
are put in the dashboard's words here, at the service boundary, and left as they are for the CLI.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from contextlib import contextmanager

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field

from unit_collect.app.service.datasets import kept_duration
from unit_collect.app.service.deps import DatasetsDep, RigDep
from unit_collect.app.service.errors import Conflict, Invalid, NotFound, responses
from unit_collect.app.service.paths import DatasetName
from unit_collect.core.splits import (
    LeakageReport,
    NoSavedSplit,
    SavedSplit,
    SplitConfig,
    SplitError,
    audit_leakage,
    load_split,
    make_split,
    save_split,
    split_indices,
)
from unit_collect.core.store import EpisodeStore

logger = logging.getLogger(__name__)

router = APIRouter(tags=["splits"], responses=responses(404, 409))

AUDIT_MAX_FRAMES = 600  # enough to catch re-recorded presses; keeps the request well under a second


class SplitView(BaseModel):
    """A split with the episode indices of each side, and whether it is the dataset's frozen split."""

    split: SavedSplit
    indices: dict[str, list[int]] = Field(description="Side -> episode indices in the store now.")
    frozen: bool
    minutes: dict[str, float] = Field(default_factory=dict, description="Side -> minutes of kept frames.")
    warnings: list[str] = Field(
        default_factory=list, description="What is wrong with this split, e.g. a side left empty."
    )

    replaced: str | None = Field(
        None, description="Digest of the frozen split this freeze replaced (only in the answer to PUT)."
    )


class SplitRequest(SplitConfig):
    """A split config as the page sends it: JSON types taken as they are (``"1"`` is not a seed, ``0``
    is not ``false``), so what the schema says is what is accepted."""

    model_config = ConfigDict(extra="forbid", strict=True)


class SplitFreeze(SplitRequest):
    """A split config, and whether it may replace a frozen split that differs (default: refuse, 409)."""

    replace: bool = Field(
        False, description="Replace the dataset's frozen split; without it a different split is refused."
    )


def _view(store: EpisodeStore, split: SavedSplit, frozen: bool) -> SplitView:
    indices = split_indices(store, split)
    metas = store.episode_metas()
    minutes = {side: sum(kept_duration(metas[i]) or 0.0 for i in idx) / 60.0 for side, idx in indices.items()}
    return SplitView(
        split=split, indices=indices, frozen=frozen, minutes=minutes, warnings=_empty_sides(split, indices)
    )


def _empty_sides(split: SavedSplit, indices: dict[str, list[int]]) -> list[str]:
    """A side the split asks for (train always, val/test when their ratio is above 0) with no episode."""
    wanted = {"train": 1.0, "val": split.val_ratio, "test": split.test_ratio}
    warnings = []
    for side, ratio in wanted.items():
        if ratio > 0 and not indices.get(side):
            warnings.append(
                f"the {side} side is empty: "
                + (
                    "no job can train on this split"
                    if side == "train"
                    else f"nothing to evaluate on ({side})"
                )
                + " (record more episodes, or change the ratios or Group by)"
            )
    return warnings


@contextmanager
def _dashboard_words(dataset: str) -> Iterator[None]:
    """Split errors in the page's words: the Group by field for ``--group-by``, the Splits page's
    Freeze for ``unit-collect split``."""
    try:
        yield
    except NoSavedSplit as exc:
        raise NotFound(
            f"dataset {dataset!r} has no frozen split yet: "
            "make one with Preview and Freeze on the Splits page"
        ) from exc
    except SplitError as exc:
        text = re.sub(r"--group-by (\S+):", r"Group by \1:", str(exc))
        text = text.replace("with `unit-collect split`", "with Freeze on the Splits page")
        raise Invalid(text) from exc


def _frozen(store: EpisodeStore) -> SavedSplit | None:
    try:
        return load_split(store)
    except NoSavedSplit:
        return None


@router.post("/api/datasets/{dataset}/split/preview", response_model=SplitView)
def preview_split(dataset: DatasetName, body: SplitRequest, datasets: DatasetsDep) -> SplitView:
    """Compute a split without saving it."""
    store = datasets.get(dataset)
    with _dashboard_words(dataset):
        return _view(store, make_split(store, SplitConfig.model_validate(body.model_dump())), frozen=False)


@router.put("/api/datasets/{dataset}/split", response_model=SplitView)
def freeze_split(dataset: DatasetName, body: SplitFreeze, datasets: DatasetsDep, rig: RigDep) -> SplitView:
    """Compute the split and freeze it into the dataset (what every training job then uses).

    A first freeze, or one that gives the frozen split again, needs nothing more. A different split
    while one is frozen is refused (409) unless ``replace`` is true; the replaced digest is logged and
    returned as ``replaced``.
    """
    config = SplitConfig.model_validate(body.model_dump(exclude={"replace"}))
    with datasets.edit(dataset, recording=rig.is_recording(dataset)) as store, _dashboard_words(dataset):
        split = make_split(store, config).sealed()
        old = _frozen(store)
        replaced = old.digest if old is not None and old.digest != split.digest else None
        if replaced and not body.replace:
            raise Conflict(
                f"dataset {dataset!r} already has a frozen split (digest {replaced[:12]}, "
                f"train {len(old.train)} / val {len(old.val)} / test {len(old.test)}) that jobs train on; "
                "this one differs: confirm to replace it (send replace: true)"
            )
        save_split(store, split)
    if replaced:
        logger.warning("dataset %r: frozen split %s replaced by %s", dataset, replaced, split.digest)
    return _view(store, split, frozen=True).model_copy(update={"replaced": replaced})


@router.get("/api/datasets/{dataset}/split", response_model=SplitView)
def get_split(dataset: DatasetName, datasets: DatasetsDep) -> SplitView:
    """The frozen split (404 when the dataset has none: see ``frozen_split`` in the dataset's info)."""
    store = datasets.get(dataset)
    with _dashboard_words(dataset):
        return _view(store, load_split(store), frozen=True)


@router.get("/api/datasets/{dataset}/split/audit", response_model=LeakageReport)
def audit_split(dataset: DatasetName, datasets: DatasetsDep) -> LeakageReport:
    """Near-duplicate frames on different sides of the frozen split."""
    store = datasets.get(dataset)
    with _dashboard_words(dataset):
        return audit_leakage(store, load_split(store), max_frames=AUDIT_MAX_FRAMES)
