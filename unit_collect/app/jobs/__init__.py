"""The training job queue and its executors (see :mod:`unit_collect.app.jobs.queue`).

- :mod:`~unit_collect.app.jobs.queue`: :class:`JobQueue` (SQLite, order, chaining, cancel, resume, restarts);
- :mod:`~unit_collect.app.jobs.records`: :class:`JobState`, :class:`JobRecord`, the queue's errors;
- :mod:`~unit_collect.app.jobs.configs`: :func:`build_job_config` (a job's config, resolved like the CLI);
- :mod:`~unit_collect.app.jobs.executor`: the executor interface; :mod:`~unit_collect.app.jobs.local`
  (subprocesses, the default) and :mod:`~unit_collect.app.jobs.slurm` (a SLURM cluster through sbatch);
- :mod:`~unit_collect.app.jobs.settings`: which executor, and its defaults, from a config file.

The job kinds are :data:`training.kinds.JOB_KINDS` (re-exported here as before).
"""

from training.kinds import JOB_KINDS, JobKind
from training.rundir import loads_finite
from unit_collect.app.jobs.configs import build_job_config
from unit_collect.app.jobs.executor import default_train_command
from unit_collect.app.jobs.queue import JobQueue
from unit_collect.app.jobs.records import (
    RESUMABLE,
    TERMINAL,
    JobError,
    JobRecord,
    JobState,
    UnknownJob,
)

__all__ = [
    "JOB_KINDS",
    "RESUMABLE",
    "TERMINAL",
    "JobError",
    "JobKind",
    "JobQueue",
    "JobRecord",
    "JobState",
    "UnknownJob",
    "build_job_config",
    "default_train_command",
    "loads_finite",
]
