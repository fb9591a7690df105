"""Read-side views of training jobs for the Jobs page: results against the baseline, the config a job ran
with (Compare shows the differences), and soft delete with restore.

**Results.** A run's ``summary.json`` holds its final metrics (``final``, or ``final_eval`` for
pretraining) and, where the job computed one, a baseline (``baseline`` or ``constant_baseline``: the
metrics of predicting a constant, e.g. the training set's mean pose or its majority class) and a
``verdict``. The page shows each metric with its unit, the baseline beside it, and a flag where the model
is no better than the baseline; the verdict, when the summary has one, is shown as the job's verdict.
Nothing is computed that the summary does not hold: no baseline in the summary, no baseline column.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter
from pydantic import BaseModel, Field

from unit_collect.app.jobs import TERMINAL, JobQueue
from unit_collect.app.service.deps import JobsDep, TrashDep
from unit_collect.app.service.errors import Conflict, NotFound, responses
from unit_collect.app.service.paths import JobId

router = APIRouter(tags=["jobs"], responses=responses(404, 409))

#: (pattern on the metric name, unit shown, which way is better)
_METRIC_KINDS: list[tuple[str, str, Literal["lower", "higher"]]] = [
    (r"_mm(_[xyz])?$", "mm", "lower"),
    (r"_rad$", "rad", "lower"),
    (r"_deg$", "deg", "lower"),
    (r"^accuracy$|_acc(uracy)?$", "fraction", "higher"),
    (r"cross_entropy", "nats", "lower"),
    (r"l1", "mean |error|, pixels 0-1", "lower"),
    (r"loss|err|mae|mse", "", "lower"),
]


class MetricRow(BaseModel):
    metric: str
    value: float
    unit: str = ""
    better: Literal["lower", "higher"] | None = Field(None, description="Which way is better, when known.")
    baseline: float | None = Field(None, description="The summary's baseline for this metric, if any.")
    no_better: bool | None = Field(
        None, description="True: the model does not beat the baseline on this metric (null: no baseline)."
    )


class JobResults(BaseModel):
    metrics: list[MetricRow]
    baseline_name: str | None = Field(None, description="What the baseline is, as the summary names it.")
    verdict: str | None = Field(None, description="The summary's verdict, in its words.")
    no_better: bool | None = Field(
        None,
        description="The model is no better than the baseline: the summary's verdict when it says so, else "
        "true when any metric with a baseline is not better. Null when there is nothing to compare with.",
    )


def _kind(metric: str) -> tuple[str, Literal["lower", "higher"] | None]:
    for pattern, unit, better in _METRIC_KINDS:
        if re.search(pattern, metric):
            return unit, better
    return "", None


def _numbers(section: Any) -> dict[str, float]:
    if not isinstance(section, dict):
        return {}
    return {k: float(v) for k, v in section.items() if isinstance(v, int | float) and not isinstance(v, bool)}


def _verdict(summary: dict[str, Any]) -> tuple[str | None, bool | None]:
    """(text, no_better) of the summary's ``verdict``: a string, or a mapping with a text and a flag."""
    verdict = summary.get("verdict")
    if isinstance(verdict, str):
        return verdict, None
    if not isinstance(verdict, dict):
        return None, None
    text = next((str(verdict[k]) for k in ("text", "summary", "message", "verdict") if k in verdict), None)
    flag = None
    for key, inverted in (("better_than_baseline", True), ("beats_baseline", True), ("no_better", False)):
        if isinstance(verdict.get(key), bool):
            flag = not verdict[key] if inverted else verdict[key]
            break
    return text, flag


def results_of(summary: dict[str, Any]) -> JobResults:
    """The results table of a ``summary.json`` (see the module docstring)."""
    final = _numbers(summary.get("final")) or _numbers(summary.get("final_eval"))
    raw_baseline = summary.get("baseline", summary.get("constant_baseline"))
    baseline_name = None
    if isinstance(raw_baseline, dict) and isinstance(raw_baseline.get("metrics"), dict):
        baseline_name = str(raw_baseline.get("name") or raw_baseline.get("kind") or "") or None
        raw_baseline = raw_baseline["metrics"]
    baseline = _numbers(raw_baseline)
    if baseline and baseline_name is None:
        baseline_name = "constant" if "constant_baseline" in summary else "baseline"
    rows = []
    for metric, value in final.items():
        unit, better = _kind(metric)
        base = baseline.get(metric)
        no_better = None
        if base is not None and better is not None:
            no_better = value >= base if better == "lower" else value <= base
        rows.append(
            MetricRow(
                metric=metric, value=value, unit=unit, better=better, baseline=base, no_better=no_better
            )
        )
    text, flag = _verdict(summary)
    if flag is None:
        compared = [r.no_better for r in rows if r.no_better is not None]
        flag = any(compared) if compared else None
    return JobResults(metrics=rows, baseline_name=baseline_name, verdict=text, no_better=flag)


@router.get("/api/jobs/{job_id}/results", response_model=JobResults)
def job_results(job_id: JobId, jobs: JobsDep) -> JobResults:
    """The finished job's metrics with units, the baseline beside each and whether the model beats it."""
    summary = jobs.read_summary(job_id)
    if summary is None:
        raise NotFound(f"job {job_id} has no results yet (no summary.json: it has not finished)")
    return results_of(summary)


@router.get("/api/jobs/{job_id}/config", response_model=dict[str, Any])
def job_config(job_id: JobId, jobs: JobsDep) -> dict[str, Any]:
    """The config the job was launched with (its run directory's job_config.json)."""
    path = _run_file(jobs, job_id, "job_config.json")
    return json.loads(path.read_text())


def _run_file(jobs: JobQueue, job_id: str, name: str) -> Path:
    path = Path(jobs.get(job_id).run_dir) / name
    if not path.is_file():
        raise NotFound(f"job {job_id} has no {name}")
    return path


class DeletedJob(BaseModel):
    id: str
    deleted: bool


@router.delete("/api/jobs/{job_id}", response_model=DeletedJob)
def delete_job(job_id: JobId, jobs: JobsDep, trash: TrashDep) -> DeletedJob:
    """Hide a finished job from the queue (its run directory is kept; undo: POST
    /api/trash/jobs/{id}/restore). 409 for a queued or running job, and for a pretraining run that a
    waiting job still needs."""
    job = jobs.get(job_id)
    if job.state not in TERMINAL:
        raise Conflict(f"job {job_id} is {job.state.value}: cancel it before deleting it")
    waiting = [j.id for j in jobs.list() if j.depends_on == job_id and j.state not in TERMINAL]
    if waiting:
        raise Conflict(f"job {job_id} is the representation of {', '.join(waiting)}, which wait for it")
    trash.set_job_deleted(job_id, True)
    return DeletedJob(id=job_id, deleted=True)


@router.get("/api/trash/jobs", response_model=list[str])
def deleted_jobs(trash: TrashDep) -> list[str]:
    """Ids of the deleted jobs."""
    return sorted(trash.jobs())


@router.post("/api/trash/jobs/{job_id}/restore", response_model=DeletedJob)
def restore_job(job_id: JobId, jobs: JobsDep, trash: TrashDep) -> DeletedJob:
    jobs.get(job_id)
    if job_id not in trash.jobs():
        raise NotFound(f"job {job_id} is not deleted")
    trash.set_job_deleted(job_id, False)
    return DeletedJob(id=job_id, deleted=False)
