"""Recording, owned by the server: one at a time across all browsers, unaffected by page reloads."""

from __future__ import annotations

from fastapi import APIRouter

from unit_collect.app.service.deps import RigDep
from unit_collect.app.service.errors import responses
from unit_collect.app.service.models import RecordingSelect, RecordingStart, RecordingStatus

router = APIRouter(tags=["recording"], responses=responses(404, 409, 503))


@router.get("/api/recording", response_model=RecordingStatus)
def recording_status(rig: RigDep) -> RecordingStatus:
    """The shared state: dataset, object, health line, last episode."""
    return rig.status()


@router.post("/api/recording/select", response_model=RecordingStatus)
def select(body: RecordingSelect, rig: RigDep) -> RecordingStatus:
    """Choose the dataset (created if new) and object to record; only while idle."""
    rig.select(body.dataset, body.object)
    return rig.status()


@router.post("/api/recording/start", response_model=RecordingStatus, status_code=202)
def start(body: RecordingStart, rig: RigDep) -> RecordingStatus:
    """Start an episode after the countdown (409 when one is already running)."""
    return rig.start(body)


@router.post("/api/recording/stop", response_model=RecordingStatus)
def stop(rig: RigDep) -> RecordingStatus:
    """End and commit the episode (or cancel the countdown); a no-op when idle."""
    return rig.stop()


@router.post("/api/recording/discard-last", response_model=RecordingStatus)
def discard_last(rig: RigDep) -> RecordingStatus:
    """Soft-delete the episode this rig recorded last into the selected dataset, to record it again.

    Undo with ``POST /api/datasets/{dataset}/episodes/{index}/undelete`` (``discarded`` names it). 409
    while recording, when nothing was recorded into the dataset since it was selected, and when that
    episode is no longer the dataset's last one (or is deleted already): never another episode.
    """
    return rig.discard_last()
