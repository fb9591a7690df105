"""Which executor runs jobs, and its settings, from the executor config file (docs/cluster.md).

The file (YAML) is ``--executor-config FILE``, else ``$UNIT_COLLECT_EXECUTOR_CONFIG``, else
``~/.config/unit-collect/executor.yaml`` when it exists::

    local:
      nice: 10                               # CPU niceness of local jobs (0: as the server)
    slurm:
      shared_roots: [/shared/lab]            # folders this machine and the compute nodes both see
      python: /shared/lab/unit/.venv/bin/python   # the interpreter the nodes run (default: this one)
      setup: ["module load cuda/12.4"]       # shell lines run in the job before training
      poll_s: 5                              # seconds between squeue calls
      cancel_grace_s: 30                     # SIGTERM -> scancel (kill) when a cancelled job lingers
      defaults:                              # a job's resources when it names none (SlurmResources)
        partition: gpu
        gpus_per_node: 1
        time: "12:00:00"
        account: mylab

The executor itself is chosen on the command line (``--executor slurm``), never by the file alone, so a
training command inside a cluster job can never submit itself again.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from unit_collect.app.jobs.executor import Executor, ExecutorError
from unit_collect.app.jobs.local import LOCAL_JOB_NICE, LocalExecutor
from unit_collect.app.jobs.slurm import SlurmExecutor, SlurmSettings

ENV_VAR = "UNIT_COLLECT_EXECUTOR_CONFIG"
DEFAULT_PATH = Path("~/.config/unit-collect/executor.yaml")
EXECUTORS = ("local", "slurm")


class LocalSettings(BaseModel):
    """Settings of the local executor."""

    model_config = ConfigDict(extra="forbid")

    nice: int = Field(
        LOCAL_JOB_NICE,
        ge=0,
        le=19,
        description="CPU niceness of local jobs: the machine that trains is often the one that records, "
        "and capture, the recorder and the dashboard must not wait behind a training job (0: no lower).",
    )


class ExecutorSettings(BaseModel):
    """The whole executor config file."""

    model_config = ConfigDict(extra="forbid")

    local: LocalSettings = Field(default_factory=LocalSettings)
    slurm: SlurmSettings | None = None


def config_path(path: Path | None = None) -> Path | None:
    """The executor config file to read: ``path``, else ``$UNIT_COLLECT_EXECUTOR_CONFIG``, else the
    default file when it exists (None: no file)."""
    if path is not None:
        return path
    if os.environ.get(ENV_VAR):
        return Path(os.environ[ENV_VAR])
    default = DEFAULT_PATH.expanduser()
    return default if default.is_file() else None


def load_settings(path: Path | None = None) -> ExecutorSettings:
    """The executor settings of :func:`config_path` (empty without a file); :class:`ExecutorError`
    naming the file and the field for anything wrong in it."""
    chosen = config_path(path)
    if chosen is None:
        return ExecutorSettings()
    try:
        data = yaml.safe_load(Path(chosen).read_text()) or {}
        return ExecutorSettings.model_validate(data)
    except OSError as exc:
        raise ExecutorError(f"cannot read the executor config {chosen}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ExecutorError(f"executor config {chosen} is not valid YAML: {exc}") from None
    except ValidationError as exc:
        where = "; ".join(
            f"{'.'.join(map(str, e['loc']))}: {e['msg'].removeprefix('Value error, ')}" for e in exc.errors()
        )
        raise ExecutorError(f"executor config {chosen}: {where}") from None


def make_executor(
    name: str,
    settings: ExecutorSettings,
    *,
    slots: list[str | None] | None = None,
    cancel_grace_s: float = 10.0,
) -> Executor:
    """The executor called ``name`` (local or slurm) with its settings."""
    if name == "local":
        return LocalExecutor(slots, cancel_grace_s=cancel_grace_s, nice=settings.local.nice)
    if name == "slurm":
        if settings.slurm is None:
            raise ExecutorError(
                "the slurm executor needs a slurm: section with shared_roots in the executor config "
                f"(--executor-config FILE, ${ENV_VAR} or {DEFAULT_PATH}); see docs/cluster.md"
            )
        return SlurmExecutor(settings.slurm)
    raise ExecutorError(f"unknown executor {name!r}; choose one of {', '.join(EXECUTORS)}")
