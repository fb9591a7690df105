"""`unit-collect bench jobs`: what each executor adds to a job's start and to its cancel.

For every executor named, ``repeats`` times (interleaved with the baseline): a tiny pretraining (the
real ``unit-collect train``, one step logged at a time, never reaching its end) is submitted through a
:class:`JobQueue` on that executor. Measured: the seconds from ``submit`` to the queue showing it
running (for a cluster: sbatch, the scheduler and the queue's squeue polling, free of the trainer's own
start-up), to its first ``metrics.jsonl`` line (its first training step), and from ``cancel`` to the
queue showing it ended. The baseline, in the same run, is the same command started directly as a
subprocess (first step) and sent SIGTERM (its exit): the difference is the executor's overhead.
"""

from __future__ import annotations

import os
import platform
import shutil
import signal
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from training.rundir import RunDir
from unit_collect.app.jobs.configs import build_job_config
from unit_collect.app.jobs.executor import Executor, default_train_command
from unit_collect.app.jobs.queue import JobQueue
from unit_collect.app.jobs.records import TERMINAL, JobState
from unit_collect.app.jobs.settings import load_settings, make_executor
from unit_collect.core.conventions import TACTILE_KEY, TIMESTAMP_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore
from unit_collect.core.store.bench import tactile_like_frames

STEPS = 1_000_000  # never reached: every run is cancelled
TIMEOUT_S = 600.0


class Timing(BaseModel):
    """Medians over the repeats, and every sample (seconds)."""

    first_step_s: float = Field(description="Submit (or process start) -> first training step logged.")
    cancel_s: float = Field(description="Cancel (or SIGTERM) -> the job seen ended.")
    first_step_samples: list[float]
    cancel_samples: list[float]


class ExecutorTiming(Timing):
    executor: str
    running_s: float = Field(description="Submit -> the queue shows the job running (median).")
    running_samples: list[float]
    overhead_first_step_s: float = Field(description="first_step_s minus the direct run's.")
    overhead_cancel_s: float = Field(description="cancel_s minus the direct run's.")


class JobsBench(BaseModel):
    date: str
    host: str
    cpus: int
    repeats: int
    direct: Timing = Field(description="The same training command as a plain subprocess (the baseline).")
    executors: list[ExecutorTiming]

    def report(self) -> str:
        rows = [
            f"bench jobs ({self.date}, {self.host}, {self.cpus} CPUs, median of {self.repeats}): seconds",
            f"{'':8s} {'submit->running':>16s} {'submit->1st step':>17s} {'overhead':>9s} "
            f"{'cancel->end':>12s} {'overhead':>9s}",
            f"{'direct':8s} {'':>16s} {self.direct.first_step_s:17.2f} {'':>9s} {self.direct.cancel_s:12.2f}",
        ]
        for e in self.executors:
            rows.append(
                f"{e.executor:8s} {e.running_s:16.2f} {e.first_step_s:17.2f} {e.overhead_first_step_s:+9.2f} "
                f"{e.cancel_s:12.2f} {e.overhead_cancel_s:+9.2f}"
            )
        return "\n".join(rows)


def _write_dataset(path: Path, episodes: int = 2, frames: int = 12) -> Path:
    """A small store of tactile-like frames (what a tiny pretraining needs; its content is not measured)."""
    images = tactile_like_frames(episodes * frames)
    with EpisodeStore.create(path) as store:
        for i in range(episodes):
            arrays = {
                TACTILE_KEY: images[i * frames : (i + 1) * frames],
                TIMESTAMP_KEY: 1.7e9 + 10 * i + np.arange(frames) / 10.0,
            }
            store.add_episode(arrays, EpisodeMeta(object="bench"))
    return path


def _wait(what: str, predicate: Callable[[], bool], poll_s: float = 0.02) -> float:
    """Seconds until ``predicate`` holds (polled every ``poll_s``)."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > TIMEOUT_S:
            raise TimeoutError(f"bench jobs: {what} not within {TIMEOUT_S:.0f} s")
        time.sleep(poll_s)
    return time.monotonic() - t0


def _logged(run: Path) -> bool:
    return RunDir(run).metrics_path.is_file() and RunDir(run).metrics_path.stat().st_size > 0


def _config(dataset: Path):
    return build_job_config(
        "pretrain", dataset=dataset, overrides={"trainer": {"steps": STEPS, "log_every": 1}}
    )


def _direct(command: list[str], dataset: Path, out: Path) -> tuple[float, float]:
    """The baseline: the queue's own command line, started as a plain subprocess."""
    run = RunDir(out)
    out.mkdir(parents=True)
    run.job_config_path.write_text(_config(dataset).model_dump_json())
    argv = [
        *command,
        "train",
        "pretrain",
        str(dataset),
        "--out",
        str(out),
        "--config",
        str(run.job_config_path),
    ]
    with open(run.job_log_path, "wb") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            first = _wait("the direct run's first step", lambda: _logged(out))
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=TIMEOUT_S)
            return first, time.monotonic() - t0
        finally:
            if proc.poll() is None:
                proc.kill()


def _queued(
    executor: Executor, command: list[str] | None, folder: Path, dataset: Path
) -> tuple[float, float, float]:
    """(submit -> first step, cancel -> end, submit -> running) of one job through a queue on ``executor``."""
    queue = JobQueue(folder / "jobs.sqlite", folder / "runs", executor=executor, command=command, poll_s=0.05)
    queue.start()
    try:
        job = queue.submit("pretrain", _config(dataset), dataset=dataset, name="bench")
        try:
            running = _wait(
                f"the {executor.name} job running", lambda: queue.get(job.id).state == JobState.RUNNING
            )
            first = running + _wait(
                f"the {executor.name} job's first step", lambda: _logged(Path(job.run_dir))
            )
            t0 = time.monotonic()
            queue.cancel(job.id)
            _wait(f"the {executor.name} job's end", lambda: queue.get(job.id).state in TERMINAL)
            return first, time.monotonic() - t0, running
        finally:
            if queue.get(job.id).state not in TERMINAL:  # a failed measurement leaves no job behind
                queue.cancel(job.id)
                queue.wait(job.id, 60)
    finally:
        queue.close()


def _timing(samples: list[tuple[float, ...]]) -> dict:
    firsts, cancels = [round(s[0], 3) for s in samples], [round(s[1], 3) for s in samples]
    return {
        "first_step_s": round(statistics.median(firsts), 3),
        "cancel_s": round(statistics.median(cancels), 3),
        "first_step_samples": firsts,
        "cancel_samples": cancels,
    }


def bench_jobs(
    executors: list[str],
    *,
    config: Path | None = None,
    repeats: int = 3,
    folder: Path | None = None,
    command: list[str] | None = None,
) -> JobsBench:
    """Measure each of ``executors`` against the direct run (see the module docstring). ``folder`` holds
    the dataset and runs (a temporary folder by default; for a cluster it must be under a shared root);
    ``command`` is the argv prefix of ``unit-collect`` (default: this installation's)."""
    settings = load_settings(config)
    made = [make_executor(name, settings) for name in executors]  # config errors before any work
    root = Path(tempfile.mkdtemp(prefix="bench-jobs-", dir=folder))
    try:
        for executor in made:
            executor.check_paths({"bench folder (--dir)": root})
        dataset = _write_dataset(root / "dataset")
        # Interleaved (direct, then each executor, repeats times) so that a change in the machine's
        # load during the run weighs on all of them alike.
        direct: list[tuple[float, float]] = []
        queued: dict[str, list[tuple[float, float, float]]] = {e.name: [] for e in made}
        for i in range(repeats):
            direct.append(_direct(command or default_train_command(), dataset, root / f"direct-{i}"))
            for executor in made:
                queued[executor.name].append(
                    _queued(executor, command, root / f"{executor.name}-{i}", dataset)
                )
        timings = []
        base = _timing(direct)
        for executor in made:
            samples = queued[executor.name]
            t = _timing(samples)
            running = [round(s[2], 3) for s in samples]
            timings.append(
                ExecutorTiming(
                    executor=executor.name,
                    running_s=round(statistics.median(running), 3),
                    running_samples=running,
                    overhead_first_step_s=round(t["first_step_s"] - base["first_step_s"], 3),
                    overhead_cancel_s=round(t["cancel_s"] - base["cancel_s"], 3),
                    **t,
                )
            )
        return JobsBench(
            date=time.strftime("%Y-%m-%d"),
            host=platform.node(),
            cpus=os.cpu_count() or 1,
            repeats=repeats,
            direct=Timing(**base),
            executors=timings,
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)
