"""Datasets of the data directory: list, create, minutes recorded per object, delete (soft) and restore."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter
from fastapi import Path as PathParam
from pydantic import BaseModel, Field

from unit_collect.app.service.deps import DatasetsDep, RigDep, SettingsDep, TrashDep
from unit_collect.app.service.errors import responses
from unit_collect.app.service.models import DatasetCreate, DatasetInfo
from unit_collect.app.service.paths import DatasetName, SafeName

router = APIRouter(tags=["datasets"], responses=responses(404, 409))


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


class DeletedDataset(BaseModel):
    name: str
    deleted: bool = Field(description="True: in the trash (DATA_DIR/datasets/.trash/NAME); false: restored.")


@router.delete("/api/datasets/{dataset}", response_model=DeletedDataset)
def delete_dataset(
    dataset: DatasetName, datasets: DatasetsDep, rig: RigDep, trash: TrashDep
) -> DeletedDataset:
    """Move the dataset to the trash (undo: POST /api/trash/datasets/{name}/restore); 409 while recording
    into it. Its files are kept whole."""
    datasets.existing_path(dataset)
    rig.release_dataset(dataset)
    datasets.release(dataset)
    trash.delete_dataset(dataset)
    return DeletedDataset(name=dataset, deleted=True)


@router.get("/api/trash/datasets", response_model=list[str])
def deleted_datasets(trash: TrashDep) -> list[str]:
    """Names of the datasets in the trash."""
    return trash.datasets()


@router.post("/api/trash/datasets/{name}/restore", response_model=DeletedDataset)
def restore_dataset(name: Annotated[SafeName, PathParam()], trash: TrashDep) -> DeletedDataset:
    """Move a deleted dataset back (409 when a dataset of that name exists again)."""
    trash.restore_dataset(name)
    return DeletedDataset(name=name, deleted=False)
