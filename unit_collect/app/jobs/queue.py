"""Training job queue: jobs persisted in SQLite, launched through an executor, the same on every executor.

The service never trains in-process (it must not import torch). A job is a validated training config
(:mod:`training.config`) written to ``<run_dir>/job_config.json`` and run as
``unit-collect train KIND DATASET --out RUN_DIR --config FILE`` (an argv list, never a shell string) by
an :class:`~unit_collect.app.jobs.executor.Executor`: local subprocesses (the default) or a SLURM
cluster. What the queue does is the same on both:

- **Order.** Queued jobs start in submission order, as far as the executor has room (local: one job
  per slot; a cluster queues them itself: a submitted job is ``queued`` until it runs, and
  ``cluster_state`` says why it waits).
- **Cancel** stops a running job (SIGTERM: the trainer saves a checkpoint and exits; harder after a
  grace period) or drops a queued one.
- **Resume** requeues a job that ended without succeeding (cancelled, failed, interrupted, timeout,
  preempted, node_fail) in the same run directory; its next launch passes ``--auto-resume``, which
  continues from the last checkpoint, or starts the run afresh when it never saved one (a job stopped
  within its first seconds).
- **Chaining.** A job may depend on another (a head on its pretraining run): it stays queued, with
  ``waiting_for`` set, until that job succeeds, and does not hold a slot meanwhile. When the job it
  waits for fails or is cancelled, it is marked failed or cancelled too, with the reason in ``error``.
  A job it waits for that ended otherwise (interrupted, timeout, ...) keeps it waiting: resume that job.
- **Restart safety.** The queue and its history live in ``jobs.sqlite``. A job still active when the
  queue opens is given to its executor to follow (a cluster job kept running meanwhile); a local one
  is stopped if it still runs and marked ``interrupted`` (resumable). Closing the queue cleanly
  interrupts its running local jobs the same way; cluster jobs keep running and are followed again
  by the next server.
- **Logs.** stdout and stderr go to ``<run_dir>/job.log``; :meth:`JobQueue.read_log` and
  :meth:`JobQueue.read_metrics` read them incrementally (by byte offset) for streaming
  (:class:`training.rundir.RunDir` does the reading).
"""

from __future__ import annotations

import json
import logging
import secrets
import shlex
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from training.rundir import JOB_CONFIG_NAME, Progress, RunDir
from unit_collect.app.jobs.configs import config_paths
from unit_collect.app.jobs.executor import Executor, ExecutorError, Launch, Observation
from unit_collect.app.jobs.local import LocalExecutor, stop_orphan
from unit_collect.app.jobs.records import (
    ACTIVE,
    RESUMABLE,
    TERMINAL,
    JobError,
    JobRecord,
    JobState,
    UnknownJob,
)

logger = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,
    kind TEXT NOT NULL,
    name TEXT NOT NULL,
    dataset TEXT NOT NULL,
    state TEXT NOT NULL,
    run_dir TEXT NOT NULL,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    returncode INTEGER,
    pid INTEGER,
    slot INTEGER,
    attempts INTEGER NOT NULL DEFAULT 0,
    resume_next INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    depends_on TEXT,
    executor TEXT NOT NULL DEFAULT 'local',
    external_id TEXT,
    cluster_state TEXT,
    resources TEXT
)
"""
# Columns added after the first release: (name, SQL type), added to older databases when they open.
_ADDED_COLUMNS = (
    ("depends_on", "TEXT"),
    ("executor", "TEXT NOT NULL DEFAULT 'local'"),
    ("external_id", "TEXT"),
    ("cluster_state", "TEXT"),
    ("resources", "TEXT"),
)
# Reading a job also reads the state of the job it depends on (to tell whether it still waits).
_SELECT = "SELECT j.*, d.state AS dep_state FROM jobs j LEFT JOIN jobs d ON d.id = j.depends_on"
_INTERRUPTED = "the server stopped while the job was running; resume it to continue"


class JobQueue:
    """Persisted queue of training jobs (see the module docstring).

    ``executor`` runs them; without one, a :class:`~unit_collect.app.jobs.local.LocalExecutor` with
    ``slots`` and ``cancel_grace_s``. ``command`` is the argv prefix of ``unit-collect`` (default: the
    executor's, :func:`~unit_collect.app.jobs.executor.default_train_command` for local jobs).
    """

    def __init__(
        self,
        db_path: Path,
        runs_dir: Path,
        *,
        slots: list[str | None] | None = None,
        command: list[str] | None = None,
        cancel_grace_s: float = 10.0,
        poll_s: float = 0.25,
        executor: Executor | None = None,
    ) -> None:
        self.db_path = Path(db_path)
        self.runs_dir = Path(runs_dir)
        self.executor = executor or LocalExecutor(slots, cancel_grace_s=cancel_grace_s)
        self.command = list(command) if command else self.executor.train_command()
        self.poll_s = poll_s
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._stopping: set[str] = set()
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.db_path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute(_SCHEMA)
        present = {row["name"] for row in self._db.execute("PRAGMA table_info(jobs)")}
        for column, sql_type in _ADDED_COLUMNS:
            if column not in present:
                self._db.execute(f"ALTER TABLE jobs ADD COLUMN {column} {sql_type}")
        self._recover()

    # --- life cycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the scheduler thread (idempotent)."""
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="job-queue", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop scheduling; running local jobs get SIGTERM and are marked interrupted (resumable), cluster
        jobs keep running (the next server follows them). Safe twice."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        with self._lock:
            if self._db is None:
                return
            for job_id in self.executor.shutdown(self._active()):
                self._update(
                    job_id,
                    state=JobState.INTERRUPTED.value,
                    finished_at=time.time(),
                    pid=None,
                    error=_INTERRUPTED,
                )
            self._db.close()
            self._db = None  # type: ignore[assignment]

    def __enter__(self) -> JobQueue:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- operations ---------------------------------------------------------------------------------

    def submit(
        self,
        kind: str,
        config: BaseModel,
        *,
        dataset: Path,
        name: str = "",
        depends_on: str | None = None,
        resources: dict[str, Any] | None = None,
    ) -> JobRecord:
        """Queue a job for a validated config; writes the config file into a fresh run directory.

        With ``depends_on`` (a job id) the job starts only once that job succeeded (see the module
        docstring); :class:`UnknownJob` when there is no such job. ``resources`` (cluster executors)
        are validated over the executor's defaults, and every file the job reads or writes is checked
        to be visible where it runs (:class:`~unit_collect.app.jobs.executor.PathNotShared`), before
        anything is written.
        """
        if depends_on is not None:
            self.get(depends_on)
        resources = self.executor.validate_resources(resources)
        job_id = f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"
        run_dir = self.runs_dir / job_id
        self.executor.check_paths({"run directory": self.runs_dir, **config_paths(config)})
        run_dir.mkdir(parents=True)
        (run_dir / JOB_CONFIG_NAME).write_text(config.model_dump_json(indent=2))
        with self._lock:
            seq = self._db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs").fetchone()[0]
            self._db.execute(
                "INSERT INTO jobs (id, seq, kind, name, dataset, state, run_dir, created_at, depends_on, "
                "executor, resources) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    job_id,
                    seq,
                    kind,
                    name or job_id,
                    str(dataset),
                    JobState.QUEUED.value,
                    str(run_dir),
                    time.time(),
                    depends_on,
                    self.executor.name,
                    None if resources is None else json.dumps(resources),
                ),
            )
        after = f", after {depends_on}" if depends_on else ""
        logger.info("queued job %s (%s on %s%s, %s)", job_id, kind, dataset, after, self.executor.name)
        self._wake.set()
        return self.get(job_id)

    def cancel(self, job_id: str) -> JobRecord:
        """Drop a queued job now, or stop a launched one (SIGTERM; harder after the grace period)."""
        with self._lock:
            job = self.get(job_id)
            if job.state == JobState.QUEUED and not self._launched(job):
                self._update(job_id, state=JobState.CANCELLED.value, finished_at=time.time())
            elif job.state in ACTIVE:
                if job_id not in self._stopping:
                    self._stopping.add(job_id)
                    self.executor.stop(job)
                    logger.info("cancelling job %s", job_id)
            else:
                raise JobError(
                    f"job {job_id} is {job.state.value}; only queued or running jobs can be cancelled"
                )
        self._wake.set()
        return self.get(job_id)

    def resume(self, job_id: str) -> JobRecord:
        """Requeue a job that ended without succeeding; it continues from its last checkpoint (or starts
        afresh when it never saved one)."""
        with self._lock:
            job = self.get(job_id)
            if job.state not in RESUMABLE:
                allowed = ", ".join(sorted(s.value for s in RESUMABLE))
                raise JobError(f"job {job_id} is {job.state.value}; only {allowed} jobs resume")
            self._update(
                job_id,
                state=JobState.QUEUED.value,
                resume_next=int(job.attempts > 0),  # a job that never ran has nothing to resume from
                error=None,
                returncode=None,
                finished_at=None,
                external_id=None,
                cluster_state=None,
            )
        self._wake.set()
        return self.get(job_id)

    def get(self, job_id: str) -> JobRecord:
        """The job with that id (:class:`UnknownJob` otherwise)."""
        with self._lock:
            row = self._db.execute(f"{_SELECT} WHERE j.id = ?", (job_id,)).fetchone()
        if row is None:
            raise UnknownJob(f"no job {job_id!r}")
        return self._record(row)

    def list(self) -> list[JobRecord]:
        """Every job, newest first."""
        with self._lock:
            rows = self._db.execute(f"{_SELECT} ORDER BY j.seq DESC").fetchall()
        return [self._record(r) for r in rows]

    def run_dir(self, job_id: str) -> Path:
        return Path(self.get(job_id).run_dir)

    def read_log(self, job_id: str, offset: int = 0) -> tuple[str, int]:
        """Log text from byte ``offset`` (at most 256 KiB) and the offset to continue from."""
        return RunDir(self.run_dir(job_id)).read_log_from(offset)

    def read_metrics(self, job_id: str, offset: int = 0) -> tuple[list[dict[str, Any]], int]:
        """Complete ``metrics.jsonl`` records from byte ``offset`` and the offset to continue from."""
        return RunDir(self.run_dir(job_id)).read_metrics_from(offset)

    def read_summary(self, job_id: str) -> dict[str, Any] | None:
        """The run's ``summary.json`` (non-finite numbers as None), or None before it is complete."""
        return RunDir(self.run_dir(job_id)).current_summary()

    def read_progress(self, job_id: str) -> Progress | None:
        """The run's ``progress.json`` (state, fraction, eta_s, last_error), or None before it exists."""
        return RunDir(self.run_dir(job_id)).current_progress()

    def wait(self, job_id: str, timeout_s: float) -> JobRecord:
        """Block until the job reaches a terminal state or ``timeout_s`` passes; returns its record."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.get(job_id)
            if job.state in TERMINAL or time.monotonic() > deadline:
                return job
            time.sleep(self.poll_s)

    # --- internals ------------------------------------------------------------------------------------

    def argv(self, job: JobRecord) -> list[str]:
        """The command line of a job launch."""
        run = RunDir(job.run_dir)
        argv = [*self.command, "train", job.kind, job.dataset, "--out", str(run.path)]
        argv += ["--config", str(run.job_config_path)]
        if job.resume_next:
            argv.append("--auto-resume")
        return argv

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._observe()
                self._launch_queued()
            except Exception:  # the scheduler must outlive any one bad job
                logger.exception("job scheduler step failed")
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _launch_queued(self) -> None:
        with self._lock:
            rows = self._db.execute(
                f"{_SELECT} WHERE j.state = ? AND j.external_id IS NULL AND j.pid IS NULL ORDER BY j.seq",
                (JobState.QUEUED.value,),
            ).fetchall()
            # Every queued job is checked even without room, so a failed dependency ends its dependants
            # at once; a waiting job never holds a slot, the next ready one gets it.
            ready = [job for job in map(self._record, rows) if self._ready(job)]
            if self.executor.capacity is not None:
                running = sum(1 for j in self._active() if self._launched(j))
                ready = ready[: max(0, self.executor.capacity - running)]
            for job in ready:
                self._launch(job)

    def _ready(self, job: JobRecord) -> bool:
        """Whether a queued job may start; ends it when the job it waits for failed or was cancelled."""
        if job.depends_on is None or job.waiting_for is None:
            return True
        try:
            dep = self.get(job.depends_on)
        except UnknownJob:
            self._end(job.id, JobState.FAILED, error=f"job {job.depends_on} it waits for no longer exists")
            return False
        if dep.state in (JobState.FAILED, JobState.CANCELLED):
            state = dep.state
            what = "was cancelled" if state == JobState.CANCELLED else "failed"
            error = f"waited for job {dep.id}, which {what}" + (f": {dep.error}" if dep.error else "")
            self._end(job.id, state, error=error)
            logger.info("job %s %s: %s", job.id, state.value, error)
        return False

    def _launch(self, job: JobRecord) -> None:
        argv = self.argv(job)
        display = "unit-collect " + shlex.join(argv[len(self.command) :])
        launch = Launch(
            job_id=job.id,
            name=job.name,
            argv=argv,
            display=display,
            run_dir=Path(job.run_dir),
            resources=job.resources,
        )
        try:
            started = self.executor.start(launch, None)
        except (OSError, ExecutorError) as exc:
            self._end(job.id, JobState.FAILED, error=f"could not start: {exc}")
            return
        running = self.executor.capacity is not None  # a cluster job is queued there until it runs
        self._update(
            job.id,
            state=(JobState.RUNNING if running else JobState.QUEUED).value,
            pid=started.pid,
            slot=started.slot,
            external_id=started.external_id,
            executor=self.executor.name,
            started_at=time.time() if running else None,
            attempts=job.attempts + 1,
            resume_next=0,
            finished_at=None,
            returncode=None,
            error=None,
            cluster_state=None,
        )
        where = f"pid {started.pid}" if started.pid else f"{self.executor.name} job {started.external_id}"
        logger.info("started job %s (%s)", job.id, where)

    def _observe(self) -> None:
        with self._lock:
            watched = [j for j in self._active() if self._launched(j)]
            if not watched:
                return
            for job_id, seen in self.executor.observe(watched).items():
                self._apply(self.get(job_id), seen)

    def _apply(self, job: JobRecord, seen: Observation) -> None:
        """Record what the executor saw of a launched job."""
        if seen.phase == "ended":
            self._stopping.discard(job.id)
            self._end(job.id, seen.state or JobState.FAILED, returncode=seen.returncode, error=seen.error)
            logger.info(
                "job %s %s (exit code %s)", job.id, (seen.state or JobState.FAILED).value, seen.returncode
            )
            return
        fields: dict[str, Any] = {"cluster_state": seen.detail}
        if seen.phase == "running" and job.state != JobState.RUNNING:
            fields.update(state=JobState.RUNNING.value, started_at=time.time())
        elif seen.phase == "pending" and job.state != JobState.QUEUED:
            fields["state"] = JobState.QUEUED.value  # requeued by the cluster (preemption, node failure)
        if any(getattr(job, k) != v for k, v in fields.items()):
            self._update(job.id, **fields)

    def _end(
        self, job_id: str, state: JobState, *, returncode: int | None = None, error: str | None = None
    ) -> None:
        self._update(
            job_id, state=state.value, returncode=returncode, pid=None, finished_at=time.time(), error=error
        )

    def _recover(self) -> None:
        for job in self._active():
            if not self._launched(job):
                continue
            if job.executor == self.executor.name and self.executor.adopt(job):
                logger.info("following job %s (%s job %s) again", job.id, job.executor, job.external_id)
                continue
            if job.executor == "local":
                stop_orphan(job)  # an orphan of the previous server: a resume must never race it
                error = _INTERRUPTED
            else:
                error = (
                    f"it was launched on {job.executor} (job {job.external_id}), which this server does not "
                    f"follow: start the dashboard with --executor {job.executor}, or resume it here"
                )
            self._end(job.id, JobState.INTERRUPTED, error=error)
            logger.warning("job %s was active when the server stopped: marked interrupted", job.id)

    def _active(self) -> list[JobRecord]:
        rows = self._db.execute(
            f"{_SELECT} WHERE j.state IN (?, ?) ORDER BY j.seq", tuple(s.value for s in ACTIVE)
        ).fetchall()
        return [self._record(r) for r in rows]

    @staticmethod
    def _launched(job: JobRecord) -> bool:
        """Whether the job was handed to an executor (a running process, or a job in a cluster's queue)."""
        return job.state == JobState.RUNNING or job.external_id is not None or job.pid is not None

    def _update(self, job_id: str, **fields: Any) -> None:
        cols = ", ".join(f"{k} = ?" for k in fields)
        with self._lock:
            self._db.execute(f"UPDATE jobs SET {cols} WHERE id = ?", (*fields.values(), job_id))

    @staticmethod
    def _record(row: sqlite3.Row) -> JobRecord:
        data = dict(row)
        data.pop("seq", None)
        dep_state = data.pop("dep_state", None)
        data["resume_next"] = bool(data["resume_next"])
        data["resources"] = json.loads(data["resources"]) if data.get("resources") else None
        waiting = data["state"] == JobState.QUEUED.value and dep_state != JobState.SUCCEEDED.value
        data["waiting_for"] = data["depends_on"] if waiting else None
        return JobRecord.model_validate(data)
