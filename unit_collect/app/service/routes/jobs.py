"""Training jobs: kinds and their form schemas, the executor, launch, list, cancel, resume, logs, metrics,
images. The same for every executor (local subprocesses or a cluster)."""

from __future__ import annotations

import asyncio
import logging
import re
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from pydantic import BaseModel, ValidationError

from training.config import ConfigError
from training.kinds import JOB_KINDS, JobKind
from training.rundir import RunDir
from unit_collect.app.jobs import RESUMABLE, TERMINAL, JobQueue, JobState, build_job_config
from unit_collect.app.jobs.configs import PATH_FIELDS
from unit_collect.app.jobs.executor import ExecutorError, PathNotShared
from unit_collect.app.jobs.records import ACTIVE
from unit_collect.app.service.deps import DatasetsDep, JobsDep, SettingsDep, TrashDep
from unit_collect.app.service.errors import (
    Conflict,
    Invalid,
    NotFound,
    invalid_config,
    invalid_fields,
    responses,
)
from unit_collect.app.service.models import (
    ExecutorInfo,
    JobCreate,
    JobKindInfo,
    JobOut,
    LogChunk,
    MetricsChunk,
)
from unit_collect.app.service.paths import NAME_PATTERN, JobId, UnsafePath, confined_path, safe_child
from unit_collect.app.service.settings import ServiceSettings

logger = logging.getLogger(__name__)

router = APIRouter(tags=["jobs"], responses=responses(404, 409))

Offset = Annotated[int, Query(ge=0, le=2**53, description="Byte offset returned by the previous call.")]
ImageName = Annotated[str, Query(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}\.png$")]
STREAM_PERIOD_S = 0.5
#: Config paths the service sets itself from checked names (the dataset, the representation).
SERVICE_SET_PATHS = frozenset(".".join(p) for p in PATH_FIELDS)


def job_out(jobs: JobQueue, job_id: str) -> JobOut:
    """A job with what its run directory says (progress, summary, image names)."""
    record = jobs.get(job_id)
    run = RunDir(record.run_dir)
    progress = jobs.read_progress(job_id)
    summary = jobs.read_summary(job_id)
    images = sorted(p.name for p in run.images_dir.glob("*.png")) if run.images_dir.is_dir() else []
    return JobOut(
        **record.model_dump(),
        progress=progress.model_dump(mode="json") if progress else None,
        summary=summary,
        images=images,
        cancellable=record.state in ACTIVE,
        resumable=record.state in RESUMABLE,
    )


@router.get("/api/jobs/kinds", response_model=list[JobKindInfo], response_model_by_alias=True)
def job_kinds() -> list[JobKindInfo]:
    """The training commands with the JSON schema of their configs (forms are built from these)."""
    return [
        JobKindInfo(
            kind=k.name,
            title=k.title,
            schema=k.model.model_json_schema(),
            defaults={p: _preset_defaults(k, p) for p in k.presets},
            needs_representation=k.needs_representation,
            path_fields=[".".join(p) for p in PATH_FIELDS],
        )
        for k in JOB_KINDS.values()
    ]


@router.get("/api/jobs/executor", response_model=ExecutorInfo)
def job_executor(jobs: JobsDep) -> ExecutorInfo:
    """Where this server's jobs run, and the schema and defaults of a job's resources there."""
    executor = jobs.executor
    model = executor.resources_model
    return ExecutorInfo(
        name=executor.name,
        resources_schema=None if model is None else model.model_json_schema(),
        defaults=executor.default_resources(),
        shared_roots=[str(r) for r in getattr(executor, "shared_roots", ())],
    )


@router.get("/api/jobs", response_model=list[JobOut])
def list_jobs(jobs: JobsDep, trash: TrashDep) -> list[JobOut]:
    """Every job, newest first, with progress (deleted ones left out: GET /api/trash/jobs)."""
    hidden = trash.jobs()
    return [job_out(jobs, j.id) for j in jobs.list() if j.id not in hidden]


@router.post("/api/jobs", response_model=JobOut, status_code=201)
def create_job(body: JobCreate, jobs: JobsDep, datasets: DatasetsDep, settings: SettingsDep) -> JobOut:
    """Validate the config against the training config model, write it to the run dir and queue the job."""
    dataset = datasets.existing_path(body.dataset)
    representation = after = None
    if body.representation is not None:
        representation, after = _representation(jobs, body.representation)
    try:
        config = build_job_config(
            body.kind,
            dataset=dataset.resolve(),
            preset=body.preset,
            overrides=body.config,
            representation=representation,
        )
    except ConfigError as exc:
        raise invalid_config(exc) from exc
    config = confine_form_paths(config, settings)
    try:
        record = jobs.submit(
            body.kind,
            config,
            dataset=dataset.resolve(),
            name=body.name,
            depends_on=after,
            resources=body.resources,
        )
    except ValidationError as exc:
        raise invalid_fields(exc, ("body", "resources")) from exc
    except PathNotShared as exc:
        raise Invalid(str(exc), errors=[{"loc": "body", "msg": str(exc)}]) from exc
    except ExecutorError as exc:
        raise Invalid(str(exc), errors=[{"loc": "body.resources", "msg": str(exc)}]) from exc
    return job_out(jobs, record.id)


@router.get("/api/jobs/{job_id}", response_model=JobOut)
def get_job(job_id: JobId, jobs: JobsDep) -> JobOut:
    return job_out(jobs, job_id)


@router.post("/api/jobs/{job_id}/cancel", response_model=JobOut)
def cancel_job(job_id: JobId, jobs: JobsDep) -> JobOut:
    """Cancel a queued job, or stop a running one (SIGTERM: it checkpoints and exits)."""
    jobs.cancel(job_id)
    return job_out(jobs, job_id)


@router.post("/api/jobs/{job_id}/resume", response_model=JobOut)
def resume_job(job_id: JobId, jobs: JobsDep) -> JobOut:
    """Requeue a job that ended without succeeding; it continues from its last checkpoint (or starts
    afresh when it was stopped before its first one)."""
    jobs.resume(job_id)
    return job_out(jobs, job_id)


@router.get("/api/jobs/{job_id}/log", response_model=LogChunk)
def job_log(job_id: JobId, jobs: JobsDep, offset: Offset = 0) -> LogChunk:
    """The job's stdout/stderr from byte ``offset`` (at most 256 KiB per call)."""
    text, end = jobs.read_log(job_id, offset)
    return LogChunk(text=text, offset=end)


@router.get("/api/jobs/{job_id}/metrics", response_model=MetricsChunk)
def job_metrics(job_id: JobId, jobs: JobsDep, offset: Offset = 0) -> MetricsChunk:
    """Complete ``metrics.jsonl`` records from byte ``offset``."""
    records, end = jobs.read_metrics(job_id, offset)
    return MetricsChunk(records=records, offset=end)


@router.get("/api/jobs/{job_id}/image", response_class=FileResponse)
def job_image(job_id: JobId, name: ImageName, jobs: JobsDep) -> FileResponse:
    """One PNG of the run's images/ directory (reconstruction grids, latent images)."""
    images = RunDir(jobs.get(job_id).run_dir).images_dir
    path = safe_child(images, name.removesuffix(".png"), suffix=".png")
    if not path.is_file():
        raise NotFound(f"job {job_id} has no image {name!r}")
    return FileResponse(path, media_type="image/png")


@router.websocket("/ws/jobs/{job_id}")
async def stream_job(websocket: WebSocket, job_id: str, jobs: JobsDep) -> None:
    """Pushes ``{"job", "log", "metrics"}`` every 0.5 s: the record, new log text and new metric records.

    Ends (close code 1000) after the message that reports a finished job; unknown ids close with 4404.
    """
    await websocket.accept()
    if not _valid_id(job_id) or not _exists(jobs, job_id):
        await websocket.close(code=4404, reason=f"no job {job_id!r}")
        return
    log_at = metrics_at = 0
    try:
        while True:
            # One worker-thread hop per tick for the record, the log and the metrics.
            job, (text, log_at), (records, metrics_at) = await asyncio.to_thread(
                _stream_tick, jobs, job_id, log_at, metrics_at
            )
            await websocket.send_json({"job": job.model_dump(mode="json"), "log": text, "metrics": records})
            if job.state in TERMINAL and not text and not records:
                await websocket.close(code=1000)
                return
            await asyncio.sleep(STREAM_PERIOD_S)
    except WebSocketDisconnect:
        return


def _stream_tick(
    jobs: JobQueue, job_id: str, log_at: int, metrics_at: int
) -> tuple[JobOut, tuple[str, int], tuple[list[dict[str, Any]], int]]:
    return job_out(jobs, job_id), jobs.read_log(job_id, log_at), jobs.read_metrics(job_id, metrics_at)


def _preset_defaults(kind: JobKind, preset: str) -> dict[str, Any]:
    placeholder = Path("/") if kind.needs_representation else None
    config = build_job_config(kind.name, dataset=Path("/"), preset=preset, representation=placeholder)
    return config.model_dump(mode="json")


def _valid_id(job_id: str) -> bool:
    return re.fullmatch(NAME_PATTERN, job_id) is not None


def _exists(jobs: JobQueue, job_id: str) -> bool:
    try:
        jobs.get(job_id)
    except KeyError:
        return False
    return True


def _representation(jobs: JobQueue, job_id: str) -> tuple[Path, str | None]:
    """The run directory of a pretraining job (what heads and policies load) and the job to wait for.

    A pretraining job still queued or running is accepted: the new job is queued behind it.
    """
    job = jobs.get(job_id)
    if job.kind != "pretrain":
        raise NotFound(f"job {job_id} is a {job.kind} job; the representation must come from a pretrain job")
    if job.state != JobState.SUCCEEDED and job.state not in ACTIVE:
        raise Conflict(
            f"pretraining job {job_id} is {job.state.value}; resume it first or pick another representation"
        )
    return Path(job.run_dir).resolve(), (job.id if job.state in ACTIVE else None)


def confine_form_paths(config: BaseModel, settings: ServiceSettings) -> BaseModel:
    """``config`` with every path that came from the form (e.g. ``loss.lpips_path``) resolved inside the
    weights folder or the data directory; a path elsewhere, or a file that is not there, is a 422 on its
    field. A relative path is a name in the weights folder. The dataset and representation paths are the
    service's own (from checked names) and are left alone."""
    data = config.model_dump(mode="python")
    roots = [settings.weights_folder, settings.data_dir]
    problems = []
    for dotted, value in _paths_of(config):
        if dotted in SERVICE_SET_PATHS:
            continue
        loc = f"body.config.{dotted}"
        try:
            resolved = confined_path(value, roots, base=settings.weights_folder)
        except UnsafePath as exc:
            problems.append({"loc": loc, "msg": str(exc)})
            continue
        if not resolved.is_file():
            problems.append({"loc": loc, "msg": f"no file {resolved} (put it in {settings.weights_folder})"})
            continue
        node = data
        *parents, last = dotted.split(".")
        for part in parents:
            node = node[part]
        node[last] = resolved
    if problems:
        raise Invalid(
            f"invalid job config: {'; '.join(p['loc'] + ': ' + p['msg'] for p in problems)}", problems
        )
    return type(config).model_validate(data)


def _paths_of(model: BaseModel, prefix: str = "") -> list[tuple[str, Path]]:
    """``(dotted field, value)`` of every field of ``model`` and its sections that holds a path."""
    out: list[tuple[str, Path]] = []
    for name in type(model).model_fields:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            out += _paths_of(value, f"{prefix}{name}.")
        elif isinstance(value, Path):
            out.append((f"{prefix}{name}", value))
    return out
