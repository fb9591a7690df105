"""Datasets of the data directory: list, create, minutes recorded per object."""

from __future__ import annotations

from fastapi import APIRouter

from unit_collect.app.service.deps import DatasetsDep, RigDep, SettingsDep
from unit_collect.app.service.models import DatasetCreate, DatasetInfo
from unit_collect.app.service.paths import DatasetName

router = APIRouter(tags=["datasets"])


@router.get("/api/datasets", response_model=list[DatasetInfo])
def list_datasets(datasets: DatasetsDep, rig: RigDep, settings: SettingsDep) -> list[DatasetInfo]:
    """Every dataset with its episode count and minutes per object."""
    return [
        datasets.info(n, target_minutes=settings.target_minutes, recording=rig.is_recording(n))
        for n in datasets.names()
    ]


@router.post("/api/datasets", response_model=DatasetInfo, status_code=201)
def create_dataset(body: DatasetCreate, datasets: DatasetsDep, settings: SettingsDep) -> DatasetInfo:
    """Create an empty dataset (409 if the name is taken)."""
    datasets.create(body.name)
    return datasets.info(body.name, target_minutes=settings.target_minutes, recording=False)


@router.get("/api/datasets/{dataset}", response_model=DatasetInfo)
def get_dataset(
    dataset: DatasetName, datasets: DatasetsDep, rig: RigDep, settings: SettingsDep
) -> DatasetInfo:
    return datasets.info(dataset, target_minutes=settings.target_minutes, recording=rig.is_recording(dataset))
