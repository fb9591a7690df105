"""``GET /api/health``: what is connected, what is recording, how much disk is left."""

from __future__ import annotations

import shutil
from pathlib import Path

from fastapi import APIRouter

from unit_collect.app.jobs import JobState
from unit_collect.app.service.datasets import layout_hints
from unit_collect.app.service.deps import ContextDep
from unit_collect.app.service.models import BackgroundTask, DeviceHealth, HealthResponse

router = APIRouter(tags=["health"])


@router.get("/api/health", response_model=HealthResponse)
def health(ctx: ContextDep) -> HealthResponse:
    """Devices, recording state, viewer port, job counts, free disk space and setup hints."""
    settings, rig = ctx.settings, ctx.rig
    sensor_info = getattr(rig.sensor, "info", None)
    sensor = DeviceHealth(
        spec=settings.sensor,
        connected=bool(rig.sensor is not None and rig.sensor.is_connected),
        detail=rig.sensor_error or (f"{sensor_info.name} ({sensor_info.serial})" if sensor_info else ""),
    )
    mocap_detail = rig.mocap_error or ""
    if rig.mocap is not None and not mocap_detail:
        stats = rig.mocap.stats()
        mocap_detail = f"{stats.source}: {stats.rate_hz:.0f} Hz" + (" (silent)" if stats.silent else "")
    mocap = DeviceHealth(
        spec=settings.mocap,
        connected=bool(rig.mocap is not None and rig.mocap.is_connected),
        detail=mocap_detail or ("no mocap (--mocap none)" if settings.mocap == "none" else ""),
    )
    jobs = ctx.jobs.list()
    try:
        free = shutil.disk_usage(settings.data_dir).free / 1e9
    except OSError:
        free = None
    ok = sensor.connected and (mocap.connected or settings.mocap == "none")
    if ctx.starting and not rig.sensor_error:
        sensor.detail = sensor.detail or "starting…"
    # The selected dataset's problem is not repeated here: the Collect page shows it above Record.
    hints = layout_hints(settings.data_dir, settings.datasets_dir)
    return HealthResponse(
        status="review-only"
        if settings.sensor == "none"
        else "ok"
        if ok
        else "starting"
        if ctx.starting
        else "degraded",
        version="0.1.0",
        data_dir=str(settings.data_dir.resolve()),
        disk_free_gb=free,
        sensor=sensor,
        mocap=mocap,
        recording=rig.status() if rig.recorder is not None else None,
        viewer_port=ctx.scene.port if ctx.scene is not None else None,
        jobs_running=sum(j.state == JobState.RUNNING for j in jobs),
        jobs_queued=sum(j.state == JobState.QUEUED for j in jobs),
        auth_required=settings.auth_required,
        hints=hints,
        starting=ctx.starting,
        tasks=background_tasks(settings.data_dir),
    )


PROGRESS_DIR = ".progress"


def background_tasks(data_dir: Path) -> list[BackgroundTask]:
    """What ``DATA_DIR/.progress/*.json`` says is going on (written by e.g. `unit-collect demo`); files
    that cannot be read, or that say the work is finished, are left out."""
    tasks = []
    for path in sorted((data_dir / PROGRESS_DIR).glob("*.json")):
        try:
            task = BackgroundTask.model_validate_json(path.read_text())
        except (OSError, ValueError):
            continue
        if task.done < task.total:
            tasks.append(task)
    return tasks
