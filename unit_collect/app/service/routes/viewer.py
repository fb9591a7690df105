"""The 3D view (viser): where the page finds it, and which view it shows (live, or an episode's poses)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field

from unit_collect.app.service.deps import DatasetsDep, SceneDep
from unit_collect.app.service.errors import NotFound, responses
from unit_collect.app.service.paths import SafeName
from unit_collect.app.service.viewer_proxy import VIEWER_PATH
from unit_collect.core.conventions import POSE6D_KEY, TRUE_POSE6D_KEY

router = APIRouter(tags=["viewer"], responses=responses(404, 503))


class ViewerInfo(BaseModel):
    port: int = Field(description="viser's own port, on 127.0.0.1 only (browsers cannot reach it: use path).")
    path: str = Field(
        VIEWER_PATH, description="Where the page embeds the viewer: same origin, guarded like /api (token)."
    )
    mode: Literal["live", "episode"]


class ShowEpisode(BaseModel):
    model_config = {"extra": "forbid"}

    dataset: SafeName
    index: int = Field(ge=0, le=10_000_000)
    source: Literal["pose", "true_pose"] = Field("pose", description="Aligned mocap pose or simulator truth.")


@router.get("/api/viewer", response_model=ViewerInfo)
def viewer_info(scene: SceneDep) -> ViewerInfo:
    return ViewerInfo(port=scene.port, mode=scene.mode)  # type: ignore[arg-type]


@router.post("/api/viewer/live", response_model=ViewerInfo)
def show_live(scene: SceneDep) -> ViewerInfo:
    """Show the live sensor and object."""
    scene.show_live()
    return ViewerInfo(port=scene.port, mode="live")


@router.post("/api/viewer/episode", response_model=ViewerInfo)
def show_episode(body: ShowEpisode, scene: SceneDep, datasets: DatasetsDep) -> ViewerInfo:
    """Show an episode's object trajectory in the sensor frame."""
    store = datasets.get(body.dataset)
    key = POSE6D_KEY if body.source == "pose" else TRUE_POSE6D_KEY
    if key not in store.keys:
        raise NotFound(f"dataset {body.dataset!r} has no {key} (recorded without mocap?)")
    full = store.episode_range(body.index)
    scene.show_episode(store.read_range(key, full.start, full.stop))
    return ViewerInfo(port=scene.port, mode="episode")


@router.post("/api/viewer/episode/frame", response_model=ViewerInfo)
def show_episode_frame(scene: SceneDep, frame: Annotated[int, Query(ge=0, le=100_000_000)]) -> ViewerInfo:
    """Move the episode's object to stored frame ``frame`` (follows the player's scrubber)."""
    scene.show_episode_frame(frame)
    return ViewerInfo(port=scene.port, mode=scene.mode)  # type: ignore[arg-type]
