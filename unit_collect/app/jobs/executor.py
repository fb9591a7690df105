"""The executor interface under the job queue: where a launched job runs and how it is watched.

The queue (:class:`~unit_collect.app.jobs.queue.JobQueue`) owns the jobs, their states, chaining and
history; an executor only starts a training command, says what became of it, and stops it:

- :meth:`Executor.start` launches one job (a :class:`Launch`: its argv, run directory, resources) and
  returns its :class:`Started` handle (a pid, a SLURM job id);
- :meth:`Executor.observe` says, for the jobs it runs, whether each is pending, running or ended (an
  :class:`Observation`, with the job's end state, exit code and error);
- :meth:`Executor.stop` asks a job to stop (SIGTERM: it checkpoints and exits 3), escalating after
  its grace period at a later :meth:`observe`;
- :meth:`Executor.adopt` (when the queue opens) says whether a job it launched before a restart is
  still followed (a cluster job keeps running while the dashboard is down; a local one is not);
- :meth:`Executor.shutdown` (when the queue closes) stops what must not outlive the server.

Implementations: :mod:`~unit_collect.app.jobs.local` (subprocesses, the default) and
:mod:`~unit_collect.app.jobs.slurm` (``sbatch``). Both read the run directory the same way
(:func:`outcome_of_exit`), so a job ends the same on both.
"""

from __future__ import annotations

import sys
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import BaseModel

from training.launch import EXIT_DONE
from training.rundir import RunDir
from unit_collect.app.jobs.records import JobRecord, JobState


class ExecutorError(RuntimeError):
    """A launch or a cluster command that failed; the message says what and how to fix it."""


class PathNotShared(ExecutorError):
    """A path the job needs that the executor's machines cannot see (not under a shared root)."""


@dataclass(frozen=True)
class Launch:
    """One launch of a job: the argv of its training command, where it writes, and what it needs."""

    job_id: str
    name: str
    argv: list[str]
    #: The same command as a user would type it (``unit-collect train ...``), for the log's header.
    display: str
    run_dir: Path
    resources: Mapping[str, Any] | None = None
    env: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Started:
    """What a launch gave back: the executor's id of it (a pid for local jobs, a SLURM job id)."""

    external_id: str | None
    pid: int | None = None
    slot: int | None = None


@dataclass(frozen=True)
class Observation:
    """What an executor says about a job: ``pending`` (waiting for the cluster), ``running`` or
    ``ended`` (then ``state``, ``returncode`` and ``error`` tell how)."""

    phase: Literal["pending", "running", "ended"]
    detail: str | None = None
    state: JobState | None = None
    returncode: int | None = None
    error: str | None = None


def default_train_command() -> list[str]:
    """argv prefix that runs this installation's ``unit-collect`` (the same interpreter, no PATH lookup)."""
    return [sys.executable, "-m", "unit_collect.app.cli"]


class Executor(ABC):
    """Where jobs run (see the module docstring)."""

    name: ClassVar[str]
    #: The model of a job's ``resources`` (None: this executor takes none).
    resources_model: ClassVar[type[BaseModel] | None] = None

    @property
    @abstractmethod
    def capacity(self) -> int | None:
        """Jobs that may run at once (slots), or None when the cluster queues them itself."""

    def train_command(self) -> list[str]:
        """The argv prefix of ``unit-collect`` where the jobs run."""
        return default_train_command()

    def default_resources(self) -> dict[str, Any] | None:
        """The resources a job gets when it names none (from the executor's settings)."""
        return None

    def validate_resources(self, resources: Mapping[str, Any] | None) -> dict[str, Any] | None:
        """The job's resources over the defaults, validated (``pydantic.ValidationError`` when bad)."""
        if self.resources_model is None:
            if resources:
                raise ExecutorError(f"the {self.name} executor takes no resources (got {sorted(resources)})")
            return None
        merged = {**(self.default_resources() or {}), **(resources or {})}
        return self.resources_model.model_validate(merged).model_dump(mode="json", exclude_none=True)

    @abstractmethod
    def check_paths(self, paths: Mapping[str, Path]) -> None:
        """Raise :class:`PathNotShared` when a job's file (``{"data.dataset": path, ...}``) is not
        visible where the job runs."""

    @abstractmethod
    def start(self, launch: Launch, slot: int | None) -> Started:
        """Launch the job (``slot``: a free slot index when :attr:`capacity` is not None)."""

    @abstractmethod
    def observe(self, jobs: Sequence[JobRecord]) -> dict[str, Observation]:
        """What became of each of ``jobs`` (those this executor launched and the queue still watches)."""

    @abstractmethod
    def stop(self, job: JobRecord) -> None:
        """Ask the job to stop (SIGTERM: checkpoint and exit); a later :meth:`observe` escalates."""

    def adopt(self, job: JobRecord) -> bool:
        """After a restart: True when this executor still follows ``job`` (launched by a previous
        server); False and the queue marks it interrupted."""
        return False

    def shutdown(self, jobs: Iterable[JobRecord]) -> list[str]:
        """The queue closes: stop what must not outlive it; returns the ids of the jobs stopped."""
        return []


def failure_reason(run_dir: Path, code: int | None) -> str:
    """Why a job failed: the trainer's ``last_error`` (progress.json), else the log's last line."""
    run = RunDir(run_dir)
    progress = run.current_progress()
    if progress is not None and progress.last_error:
        return progress.last_error
    lines = [ln for ln in run.log_tail().splitlines() if ln.strip()]
    last = lines[-1] if lines else "no output"
    return f"exit code {code}: {last}"


def outcome_of_exit(code: int, *, stop_requested: bool, run_dir: Path) -> Observation:
    """The end of a job whose training command exited with ``code``: cancelled when the queue asked it
    to stop, succeeded on 0, else failed with the trainer's reason."""
    if stop_requested:
        return Observation("ended", state=JobState.CANCELLED, returncode=code)
    if code == EXIT_DONE:
        return Observation("ended", state=JobState.SUCCEEDED, returncode=code)
    return Observation("ended", state=JobState.FAILED, returncode=code, error=failure_reason(run_dir, code))


def check_shared(paths: Mapping[str, Path], roots: Sequence[Path], *, where: str) -> None:
    """Raise :class:`PathNotShared` for the first of ``paths`` that is under none of ``roots``.

    Paths and roots are compared resolved (symlinks followed), so a link into the shared filesystem
    counts as shared and a link out of it does not."""
    resolved = [Path(r).resolve() for r in roots]
    for what, path in paths.items():
        real = Path(path).resolve()
        if not any(real == r or r in real.parents for r in resolved):
            shown = ", ".join(map(str, roots)) or "none configured"
            raise PathNotShared(
                f"{what} {path} is not on a filesystem that {where} sees (shared roots: {shown}); put it "
                "under a shared root, or add that root to shared_roots in the executor config "
                "(docs/cluster.md)"
            )


__all__ = [
    "Executor",
    "ExecutorError",
    "Launch",
    "Observation",
    "PathNotShared",
    "Started",
    "check_shared",
    "default_train_command",
    "failure_reason",
    "outcome_of_exit",
]
