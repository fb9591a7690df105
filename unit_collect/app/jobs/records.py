"""A job as the queue stores it: its state, its record and the errors of queue operations."""

from __future__ import annotations

from enum import Enum
from typing import Any

from pydantic import BaseModel, Field


class JobState(str, Enum):
    """Where a job is; the same states on every executor.

    queued -> running -> succeeded | failed | cancelled. Resumable ends: ``cancelled``, ``failed``,
    ``interrupted`` (the server stopped while a local job ran) and what a cluster does to a job:
    ``timeout`` (killed at its time limit), ``preempted`` (stopped for another job and not requeued),
    ``node_fail`` (its node failed). A cluster job that is requeued goes back to ``queued``.
    """

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"
    TIMEOUT = "timeout"
    PREEMPTED = "preempted"
    NODE_FAIL = "node_fail"


ACTIVE = frozenset({JobState.QUEUED, JobState.RUNNING})
TERMINAL = frozenset(set(JobState) - ACTIVE)
RESUMABLE = TERMINAL - {JobState.SUCCEEDED}
#: Ends that a cluster caused (the job's own code did not fail): resume continues from the checkpoint.
CLUSTER_ENDS = frozenset({JobState.TIMEOUT, JobState.PREEMPTED, JobState.NODE_FAIL})


class JobError(RuntimeError):
    """A job operation that cannot be done (unknown job, wrong state); the message says why."""


class UnknownJob(JobError, KeyError):
    """No job with that id."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class JobRecord(BaseModel):
    """One job as stored in the queue database."""

    id: str
    kind: str = Field(description="Training command: one of training.kinds.JOB_KINDS.")
    name: str = Field(description="Free-text name shown in the dashboard.")
    dataset: str = Field(description="Dataset path the job trains on.")
    state: JobState
    run_dir: str
    created_at: float = Field(description="Host epoch seconds.")
    started_at: float | None = None
    finished_at: float | None = None
    returncode: int | None = None
    pid: int | None = None
    slot: int | None = Field(None, description="Index of the slot (GPU) it runs or ran on (local executor).")
    attempts: int = Field(0, description="Launches so far (1 + resumes).")
    resume_next: bool = Field(False, description="The next launch continues the run (--auto-resume).")
    error: str | None = None
    depends_on: str | None = Field(None, description="Job that must succeed before this one starts.")
    waiting_for: str | None = Field(
        None, description="The job this queued job is waiting on (depends_on until that job succeeded)."
    )
    executor: str = Field("local", description="Where its last launch ran: local or slurm.")
    external_id: str | None = Field(
        None, description="The executor's id of its last launch (the SLURM job id); null for local jobs."
    )
    cluster_state: str | None = Field(
        None, description="What the cluster last said about it, e.g. 'PENDING (Resources)'."
    )
    resources: dict[str, Any] | None = Field(
        None, description="Cluster resources of the job (partition, GPUs, time limit, ...); null: local."
    )
