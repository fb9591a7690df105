"""Episodes of a dataset: list, frames and thumbnails, pose series, labels, trim, delete and undo.

Edits persist to the store at once. They are refused (409) while an episode is being recorded into the
same dataset, so a label never races the recorder's commit.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter
from fastapi import Path as PathParam
from fastapi.responses import Response

from unit_collect.app.service.datasets import QUALITY_TAGS, review_fields
from unit_collect.app.service.deps import DatasetsDep, RigDep
from unit_collect.app.service.errors import Invalid, responses
from unit_collect.app.service.export import episode_csv, episode_mp4
from unit_collect.app.service.models import EpisodeInfo, EpisodeLabels, EpisodeSeries, TrimRequest
from unit_collect.app.service.paths import DatasetName

router = APIRouter(tags=["episodes"], responses=responses(404, 409))

Index = Annotated[int, PathParam(ge=0, le=10_000_000, description="Episode index in the dataset.")]
Frame = Annotated[
    int, PathParam(ge=0, le=100_000_000, description="Stored frame of the episode (untrimmed).")
]
JPEG_CACHE = {"Cache-Control": "no-cache"}


@router.get("/api/datasets/{dataset}/episodes", response_model=list[EpisodeInfo])
def list_episodes(dataset: DatasetName, datasets: DatasetsDep) -> list[EpisodeInfo]:
    """Every episode, deleted ones included (flagged), in store order."""
    return datasets.episodes(dataset)


@router.get("/api/datasets/{dataset}/episodes/{index}", response_model=EpisodeInfo)
def get_episode(dataset: DatasetName, index: Index, datasets: DatasetsDep) -> EpisodeInfo:
    return datasets.episode(dataset, index)


@router.patch("/api/datasets/{dataset}/episodes/{index}", response_model=EpisodeInfo)
def label_episode(
    dataset: DatasetName, index: Index, body: EpisodeLabels, datasets: DatasetsDep, rig: RigDep
) -> EpisodeInfo:
    """Change labels: object, class, tags, notes, accept/reject (status), invalid spans, split group."""
    fields = body.model_dump(exclude_unset=True)
    with datasets.edit(dataset, recording=rig.is_recording(dataset)) as store:
        meta = store.episode_meta(index)
        n = meta.n_frames or 0
        for start, stop in fields.get("invalid_spans") or []:
            if not 0 <= start < stop <= n:
                raise Invalid(f"invalid span ({start}, {stop}): need 0 <= start < stop <= {n}")
        review = fields.pop("review", None) or {"valid": "accepted", "rejected": "rejected"}.get(
            fields.pop("status", None) or ""
        )
        if review is not None:
            fields.update(review_fields(meta, review))
        if "tags" in fields:  # the recorder's quality tags are facts about the recording: always kept
            kept = [t for t in meta.tags if t in QUALITY_TAGS]
            fields["tags"] = kept + [t for t in fields["tags"] if t not in kept]
        store.relabel(index, **fields)
    rig.dataset_edited(dataset)
    return datasets.episode(dataset, index)


@router.post("/api/datasets/{dataset}/episodes/{index}/trim", response_model=EpisodeInfo)
def trim_episode(
    dataset: DatasetName, index: Index, body: TrimRequest, datasets: DatasetsDep, rig: RigDep
) -> EpisodeInfo:
    """Keep stored frames [start, stop) (non-destructive; trimming to the full range removes the trim)."""
    with datasets.edit(dataset, recording=rig.is_recording(dataset)) as store:
        store.trim(index, body.start, body.stop)
    return datasets.episode(dataset, index)


@router.delete("/api/datasets/{dataset}/episodes/{index}", response_model=EpisodeInfo)
def delete_episode(dataset: DatasetName, index: Index, datasets: DatasetsDep, rig: RigDep) -> EpisodeInfo:
    """Soft-delete (undo with POST .../undelete)."""
    with datasets.edit(dataset, recording=rig.is_recording(dataset)) as store:
        store.delete(index)
    rig.dataset_edited(dataset)
    return datasets.episode(dataset, index)


@router.post("/api/datasets/{dataset}/episodes/{index}/undelete", response_model=EpisodeInfo)
def undelete_episode(dataset: DatasetName, index: Index, datasets: DatasetsDep, rig: RigDep) -> EpisodeInfo:
    with datasets.edit(dataset, recording=rig.is_recording(dataset)) as store:
        store.undelete(index)
    rig.dataset_edited(dataset)
    return datasets.episode(dataset, index)


@router.get("/api/datasets/{dataset}/episodes/{index}/series", response_model=EpisodeSeries)
def episode_series(dataset: DatasetName, index: Index, datasets: DatasetsDep) -> EpisodeSeries:
    """Per-frame timestamps, poses and validity (stored frames) for the plots."""
    return datasets.series(dataset, index)


@router.get(
    "/api/datasets/{dataset}/episodes/{index}/frames/{frame}",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}},
)
def episode_frame(dataset: DatasetName, index: Index, frame: Frame, datasets: DatasetsDep) -> Response:
    """One stored frame as JPEG."""
    return Response(datasets.frame_jpeg(dataset, index, frame), media_type="image/jpeg", headers=JPEG_CACHE)


@router.get(
    "/api/datasets/{dataset}/episodes/{index}/thumbnail",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}},
)
def episode_thumbnail(dataset: DatasetName, index: Index, datasets: DatasetsDep) -> Response:
    """The middle frame of the kept (trimmed) range, small."""
    info = datasets.episode(dataset, index)
    start, stop = info.trim or (0, info.stored_frames or 0)
    if stop <= start:
        raise Invalid(f"episode {index} of {dataset!r} has no frames")
    jpeg = datasets.frame_jpeg(dataset, index, (start + stop - 1) // 2, quality=70, max_width=160)
    return Response(jpeg, media_type="image/jpeg", headers=JPEG_CACHE)


@router.get(
    "/api/datasets/{dataset}/episodes/{index}/export.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}}},
)
def export_csv(dataset: DatasetName, index: Index, datasets: DatasetsDep) -> Response:
    """The episode's per-frame series as CSV: timestamps, pose (mm + xyzw), pose_valid, trim and spans."""
    text = episode_csv(datasets.get(dataset), index)
    name = f"{dataset}-episode{index}.csv"
    return Response(
        text, media_type="text/csv", headers={"Content-Disposition": f'attachment; filename="{name}"'}
    )


@router.get(
    "/api/datasets/{dataset}/episodes/{index}/export.mp4",
    response_class=Response,
    responses={200: {"content": {"video/mp4": {}}}},
)
def export_mp4(dataset: DatasetName, index: Index, datasets: DatasetsDep) -> Response:
    """The episode's kept frames as an MP4 (MPEG-4 Part 2) with the frame, time and pose on each frame."""
    video, codec = episode_mp4(datasets.get(dataset), index)
    name = f"{dataset}-episode{index}.mp4"
    headers = {"Content-Disposition": f'attachment; filename="{name}"', "X-Video-Codec": codec}
    return Response(video, media_type="video/mp4", headers=headers)
