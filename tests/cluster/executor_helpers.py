"""Helpers of the SLURM executor tests: an executor config for the test cluster, queues on it, waits."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "service"))

from service_helpers import make_dataset  # noqa: E402
from slurm_cluster import wait_until  # noqa: E402

from unit_collect.app.jobs import JobQueue  # noqa: E402
from unit_collect.app.jobs.settings import load_settings, make_executor  # noqa: E402

#: The job queue's stand-in trainer (tests/service): the trainer's process contract without torch.
STAND_IN = [sys.executable, str(ROOT / "tests" / "service" / "stand_in_trainer.py")]

__all__ = [
    "ROOT",
    "STAND_IN",
    "make_dataset",
    "point_at",
    "slurm_config",
    "slurm_queue",
    "slurm_service",
    "wait_until",
]


def point_at(cluster: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make this process's SLURM commands (and so the queue's, and the jobs it submits) use ``cluster``."""
    for name in list(os.environ):
        if name.startswith(("SLURM_", "SBATCH_", "SRUN_", "SALLOC_", "SQUEUE_")):
            monkeypatch.delenv(name)
    monkeypatch.setenv("SLURM_CONF", cluster.env["SLURM_CONF"])


def slurm_config(folder: Path, shared: Path, **defaults: Any) -> Path:
    """An executor config file for the test cluster: ``shared`` and the checkout (its venv) are the
    shared roots; a job's resources default to a 10-minute limit, no early signal, plus ``defaults``."""
    path = folder / "executor.yaml"
    resources = {"time": "10", "signal_before_limit_s": 0, **defaults}
    settings = {"shared_roots": [str(shared), str(ROOT)], "poll_s": 0.5, "cancel_grace_s": 30}
    path.write_text(yaml.safe_dump({"slurm": {**settings, "defaults": resources}}))
    return path


def slurm_service(data_dir: Path, config: Path) -> Any:
    """The dashboard's settings for ``data_dir`` with its jobs on the SLURM executor of ``config`` (no
    sensor, no mocap, no viewer: these tests are about jobs)."""
    from unit_collect.app.service.settings import ServiceSettings

    return ServiceSettings(
        data_dir=data_dir, sensor="none", mocap="none", viewer=False, executor="slurm", executor_config=config
    )


def slurm_queue(folder: Path, config: Path, *, command: list[str] | None = None) -> JobQueue:
    """A started queue on the SLURM executor of ``config`` (its database and runs under ``folder``)."""
    queue = JobQueue(
        folder / "jobs.sqlite",
        folder / "runs",
        executor=make_executor("slurm", load_settings(config)),
        command=command,
        poll_s=0.1,
    )
    queue.start()
    return queue
