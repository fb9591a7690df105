"""Episode-level splits of a dataset: preview, freeze (save into the store), view, leakage audit."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from unit_collect.service.deps import DatasetsDep, RigDep
from unit_collect.service.paths import DatasetName
from unit_collect.splits import (
    LeakageReport,
    SavedSplit,
    SplitConfig,
    audit_leakage,
    load_split,
    make_split,
    save_split,
    split_indices,
)
from unit_collect.store import EpisodeStore

router = APIRouter(tags=["splits"])

AUDIT_MAX_FRAMES = 600  # enough to catch re-recorded presses; keeps the request well under a second


class SplitView(BaseModel):
    """A split with the episode indices of each side, and whether it is the dataset's frozen split."""

    split: SavedSplit
    indices: dict[str, list[int]] = Field(description="Side -> episode indices in the store now.")
    frozen: bool


def _view(store: EpisodeStore, split: SavedSplit, frozen: bool) -> SplitView:
    return SplitView(split=split, indices=split_indices(store, split), frozen=frozen)


@router.post("/api/datasets/{dataset}/split/preview", response_model=SplitView)
def preview_split(dataset: DatasetName, body: SplitConfig, datasets: DatasetsDep) -> SplitView:
    """Compute a split without saving it."""
    store = datasets.get(dataset)
    return _view(store, make_split(store, body), frozen=False)


@router.put("/api/datasets/{dataset}/split", response_model=SplitView)
def freeze_split(dataset: DatasetName, body: SplitConfig, datasets: DatasetsDep, rig: RigDep) -> SplitView:
    """Compute the split and freeze it into the dataset (what every training job then uses)."""
    with datasets.edit(dataset, recording=rig.is_recording(dataset)) as store:
        split = make_split(store, body).sealed()
        save_split(store, split)
    return _view(store, split, frozen=True)


@router.get("/api/datasets/{dataset}/split", response_model=SplitView)
def get_split(dataset: DatasetName, datasets: DatasetsDep) -> SplitView:
    """The frozen split (404 when the dataset has none)."""
    store = datasets.get(dataset)
    return _view(store, load_split(store), frozen=True)


@router.get("/api/datasets/{dataset}/split/audit", response_model=LeakageReport)
def audit_split(dataset: DatasetName, datasets: DatasetsDep) -> LeakageReport:
    """Near-duplicate frames on different sides of the frozen split."""
    store = datasets.get(dataset)
    return audit_leakage(store, load_split(store), max_frames=AUDIT_MAX_FRAMES)
