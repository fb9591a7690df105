"""Training job queue: jobs persisted in SQLite, each run as a subprocess of the training CLI.

The service never trains in-process (it must not import torch). A job is a validated training config
(:mod:`training.config`) written to ``<run_dir>/job_config.json`` and passed to
``unit-collect train KIND DATASET --out RUN_DIR --config FILE`` as an argv list (never a shell string).

- **Slots.** At most one job per slot runs at a time; a slot is a GPU id (exported as
  ``CUDA_VISIBLE_DEVICES``) or an anonymous CPU slot. Queued jobs start in submission order.
- **Cancel** sends SIGTERM to the job's process group (the trainer saves a checkpoint and exits), then
  SIGKILL after a grace period.
- **Resume** requeues a cancelled, failed or interrupted job with ``--resume`` in the same run directory.
- **Chaining.** A job may depend on another (a head on its pretraining run): it stays queued, with
  ``waiting_for`` set, until that job succeeds, and does not hold a slot meanwhile. When the job it
  waits for fails or is cancelled, it is marked failed or cancelled too, with the reason in ``error``.
  A job it waits for that was interrupted (server restart) keeps it waiting: resume that job.
- **Restart safety.** The queue and its history live in ``jobs.sqlite``. A job still marked running when
  the queue opens was orphaned by a server that died: it is stopped if it still runs and marked
  ``interrupted`` (resumable). Closing the queue cleanly does the same to its running jobs.
- **Logs.** stdout and stderr go to ``<run_dir>/job.log``; :meth:`JobQueue.read_log` and
  :meth:`JobQueue.read_metrics` read them incrementally (by byte offset) for streaming.
"""

from __future__ import annotations

import codecs
import contextlib
import json
import logging
import os
import secrets
import shlex
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field, ValidationError

from training.config import (
    HEAD_PRESETS,
    PRESETS,
    ClassifyConfig,
    ConfigError,
    PoseConfig,
    PretrainConfig,
    build_config,
    deep_merge,
)
from training.policy.config import POLICY_PRESETS, PolicyConfig
from training.rundir import Progress, RunDir

logger = logging.getLogger(__name__)

LOG_NAME = "job.log"
CONFIG_NAME = "job_config.json"
MAX_READ_BYTES = 256 * 1024


class JobState(str, Enum):
    """queued -> running -> succeeded | failed | cancelled; running -> interrupted (server died)."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"


TERMINAL = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED, JobState.INTERRUPTED})
RESUMABLE = frozenset({JobState.FAILED, JobState.CANCELLED, JobState.INTERRUPTED})


class JobError(RuntimeError):
    """A job operation that cannot be done (unknown job, wrong state); the message says why."""


class UnknownJob(JobError, KeyError):
    """No job with that id."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


@dataclass(frozen=True)
class JobKind:
    """A training command the queue can run: its config model and presets."""

    name: str
    title: str
    model: type[BaseModel]
    presets: dict[str, dict[str, Any]]
    needs_representation: bool


JOB_KINDS: dict[str, JobKind] = {
    k.name: k
    for k in (
        JobKind("pretrain", "Pretrain the UniT representation (VQGAN)", PretrainConfig, PRESETS, False),
        JobKind("pose", "Pose estimation head (3D / 6D)", PoseConfig, HEAD_PRESETS, True),
        JobKind("classify", "Object classification head", ClassifyConfig, HEAD_PRESETS, True),
        JobKind("policy", "Diffusion policy with a frozen UniT encoder", PolicyConfig, POLICY_PRESETS, True),
    )
}

# Paths are given through build_job_config's arguments (checked names), never inside the overrides.
_PATH_OVERRIDES = (("data", "dataset"), ("representation",), ("other_dataset",))


def build_job_config(
    kind: str,
    *,
    dataset: Path,
    preset: str = "tiny",
    overrides: dict[str, Any] | None = None,
    representation: Path | None = None,
) -> BaseModel:
    """The validated config of a job: ``preset`` < ``overrides`` < the dataset and representation paths.

    Raises :class:`training.config.ConfigError` for an unknown kind or preset, a path inside
    ``overrides``, or a result that is not a valid config (the message lists every bad field).
    """
    spec = JOB_KINDS.get(kind)
    if spec is None:
        raise ConfigError(f"unknown job kind {kind!r}; choose one of {', '.join(JOB_KINDS)}")
    if preset not in spec.presets:
        raise ConfigError(f"unknown preset {preset!r} for {kind}; choose one of {', '.join(spec.presets)}")
    overrides = overrides or {}
    for path in _PATH_OVERRIDES:
        node: Any = overrides
        for part in path:
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None:
            raise ConfigError(f"config.{'.'.join(path)} is set by the job's dataset/representation fields")
    named = overrides.get("preset")
    if named is not None and named != preset:
        raise ConfigError(f"conflicting presets: preset {preset}, config.preset {named}")
    flags = deep_merge(
        {k: v for k, v in overrides.items() if k != "preset"}, {"data": {"dataset": str(dataset)}}
    )
    if representation is not None:
        flags["representation"] = str(representation)
    # The CLI's own resolution (preset < flags, the section defaults the preset leaves out): a job
    # launched here gets the config that `unit-collect train` would build from the same choices.
    return build_config(spec.model, preset=preset, presets=spec.presets, flags=flags)


class JobRecord(BaseModel):
    """One job as stored in the queue database."""

    id: str
    kind: str = Field(description="Training command: pretrain, pose, classify or policy.")
    name: str = Field(description="Free-text name shown in the dashboard.")
    dataset: str = Field(description="Dataset path the job trains on.")
    state: JobState
    run_dir: str
    created_at: float = Field(description="Host epoch seconds.")
    started_at: float | None = None
    finished_at: float | None = None
    returncode: int | None = None
    pid: int | None = None
    slot: int | None = Field(None, description="Index of the slot (GPU) it runs or ran on.")
    attempts: int = Field(0, description="Launches so far (1 + resumes).")
    resume_next: bool = Field(False, description="The next launch passes --resume.")
    error: str | None = None
    depends_on: str | None = Field(None, description="Job that must succeed before this one starts.")
    waiting_for: str | None = Field(
        None, description="The job this queued job is waiting on (depends_on until that job succeeded)."
    )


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
    depends_on TEXT
)
"""
# Columns added after the first release: (name, SQL type), added to older databases when they open.
_ADDED_COLUMNS = (("depends_on", "TEXT"),)
# Reading a job also reads the state of the job it depends on (to tell whether it still waits).
_SELECT = "SELECT j.*, d.state AS dep_state FROM jobs j LEFT JOIN jobs d ON d.id = j.depends_on"


def default_train_command() -> list[str]:
    """argv prefix that runs this installation's ``unit-collect`` (the same interpreter, no PATH lookup)."""
    return [sys.executable, "-c", "from unit_collect.app.cli import main; main()"]


def _pid_runs(pid: int, run_dir: str) -> bool:
    """Whether ``pid`` is alive and is one of our jobs for ``run_dir`` (guards against pid reuse)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
    return run_dir in cmdline


class JobQueue:
    """Persisted queue of training subprocesses (see the module docstring)."""

    def __init__(
        self,
        db_path: Path,
        runs_dir: Path,
        *,
        slots: list[str | None] | None = None,
        command: list[str] | None = None,
        cancel_grace_s: float = 10.0,
        poll_s: float = 0.25,
    ) -> None:
        self.db_path = Path(db_path)
        self.runs_dir = Path(runs_dir)
        self.slots: list[str | None] = list(slots) if slots else [None]
        self.command = list(command) if command else default_train_command()
        self.cancel_grace_s = cancel_grace_s
        self.poll_s = poll_s
        self._lock = threading.RLock()
        self._procs: dict[str, subprocess.Popen] = {}
        self._cancel_at: dict[str, float] = {}
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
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
        """Stop scheduling; running jobs get SIGTERM and are marked interrupted (resumable). Safe twice."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        with self._lock:
            for job_id, proc in list(self._procs.items()):
                self._signal(proc, signal.SIGTERM)
                try:
                    proc.wait(timeout=self.cancel_grace_s)
                except subprocess.TimeoutExpired:
                    self._signal(proc, signal.SIGKILL)
                    proc.wait()
                self._update(
                    job_id,
                    state=JobState.INTERRUPTED.value,
                    finished_at=time.time(),
                    returncode=proc.returncode,
                    pid=None,
                    error="the server stopped while the job was running; resume it to continue",
                )
            self._procs.clear()
            if self._db is not None:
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
    ) -> JobRecord:
        """Queue a job for a validated config; writes the config file into a fresh run directory.

        With ``depends_on`` (a job id) the job starts only once that job succeeded (see the module
        docstring); :class:`UnknownJob` when there is no such job.
        """
        if depends_on is not None:
            self.get(depends_on)
        job_id = f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"
        run_dir = self.runs_dir / job_id
        run_dir.mkdir(parents=True)
        (run_dir / CONFIG_NAME).write_text(config.model_dump_json(indent=2))
        with self._lock:
            seq = self._db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs").fetchone()[0]
            self._db.execute(
                "INSERT INTO jobs (id, seq, kind, name, dataset, state, run_dir, created_at, depends_on) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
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
                ),
            )
        after = f", after {depends_on}" if depends_on else ""
        logger.info("queued job %s (%s on %s%s)", job_id, kind, dataset, after)
        self._wake.set()
        return self.get(job_id)

    def cancel(self, job_id: str) -> JobRecord:
        """Cancel a queued job now, or SIGTERM a running one (SIGKILL after the grace period)."""
        with self._lock:
            job = self.get(job_id)
            if job.state == JobState.QUEUED:
                self._update(job_id, state=JobState.CANCELLED.value, finished_at=time.time())
            elif job.state == JobState.RUNNING and job_id in self._procs:
                if job_id not in self._cancel_at:
                    self._cancel_at[job_id] = time.monotonic()
                    self._signal(self._procs[job_id], signal.SIGTERM)
                    logger.info("cancelling job %s (SIGTERM)", job_id)
            else:
                raise JobError(
                    f"job {job_id} is {job.state.value}; only queued or running jobs can be cancelled"
                )
        return self.get(job_id)

    def resume(self, job_id: str) -> JobRecord:
        """Requeue a cancelled, failed or interrupted job; it restarts from its last checkpoint."""
        with self._lock:
            job = self.get(job_id)
            if job.state not in RESUMABLE:
                raise JobError(
                    f"job {job_id} is {job.state.value}; only failed, cancelled or interrupted jobs resume"
                )
            self._update(
                job_id,
                state=JobState.QUEUED.value,
                resume_next=int(job.attempts > 0),  # a job that never ran has nothing to resume from
                error=None,
                returncode=None,
                finished_at=None,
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
        return _read_from(self.run_dir(job_id) / LOG_NAME, offset)

    def read_metrics(self, job_id: str, offset: int = 0) -> tuple[list[dict[str, Any]], int]:
        """Complete ``metrics.jsonl`` records from byte ``offset`` and the offset to continue from."""
        data = _read_bytes(RunDir(self.run_dir(job_id)).metrics_path, offset)
        complete = data[: data.rfind(b"\n") + 1]  # a line still being written waits for the next call
        records = []
        for line in complete.decode(errors="replace").splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                item = loads_finite(line)
                if isinstance(item, dict):
                    records.append(item)
        return records, max(0, offset) + len(complete)

    def read_summary(self, job_id: str) -> dict[str, Any] | None:
        """The run's ``summary.json`` (non-finite numbers as None), or None before it is complete."""
        try:
            summary = loads_finite(RunDir(self.run_dir(job_id)).summary_path.read_text())
        except (OSError, ValueError):  # not there yet, or being written: the next poll has it
            return None
        return summary if isinstance(summary, dict) else None

    def read_progress(self, job_id: str) -> Progress | None:
        """The run's ``progress.json`` (state, fraction, eta_s, last_error), or None before it exists."""
        try:
            return RunDir(self.run_dir(job_id)).read_progress()
        except (OSError, ValidationError):
            return None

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
        run_dir = Path(job.run_dir)
        argv = [*self.command, "train", job.kind, job.dataset, "--out", str(run_dir)]
        argv += ["--config", str(run_dir / CONFIG_NAME)]
        if job.resume_next:
            argv.append("--resume")
        return argv

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._reap()
                self._launch_queued()
            except Exception:  # the scheduler must outlive any one bad job
                logger.exception("job scheduler step failed")
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _launch_queued(self) -> None:
        with self._lock:
            busy = {self._slot_of(j) for j in self._procs}
            free = [i for i in range(len(self.slots)) if i not in busy]
            rows = self._db.execute(
                f"{_SELECT} WHERE j.state = ? ORDER BY j.seq", (JobState.QUEUED.value,)
            ).fetchall()
            # Every queued job is checked even without a free slot, so a failed dependency ends its
            # dependants at once; a waiting job never holds a slot, the next ready one gets it.
            ready = [job for job in map(self._record, rows) if self._ready(job)]
            for slot, job in zip(free, ready, strict=False):
                self._launch(job, slot)

    def _ready(self, job: JobRecord) -> bool:
        """Whether a queued job may start; ends it when the job it waits for failed or was cancelled."""
        if job.depends_on is None or job.waiting_for is None:
            return True
        try:
            dep = self.get(job.depends_on)
        except UnknownJob:
            self._update(
                job.id,
                state=JobState.FAILED.value,
                finished_at=time.time(),
                error=f"job {job.depends_on} it waits for no longer exists",
            )
            return False
        if dep.state in (JobState.FAILED, JobState.CANCELLED):
            state = JobState.CANCELLED if dep.state == JobState.CANCELLED else JobState.FAILED
            what = "was cancelled" if state == JobState.CANCELLED else "failed"
            error = f"waited for job {dep.id}, which {what}" + (f": {dep.error}" if dep.error else "")
            self._update(job.id, state=state.value, finished_at=time.time(), error=error)
            logger.info("job %s %s: %s", job.id, state.value, error)
        return False

    def _launch(self, job: JobRecord, slot: int) -> None:
        env = dict(os.environ)
        gpu = self.slots[slot]
        if gpu is not None:
            env["CUDA_VISIBLE_DEVICES"] = gpu
        env["PYTHONUNBUFFERED"] = "1"
        argv = self.argv(job)
        log_path = Path(job.run_dir) / LOG_NAME
        try:
            with open(log_path, "ab") as log:
                # What a user would type to run it by hand (the launcher may be `python -c ...`).
                log.write(f"\n$ unit-collect {shlex.join(argv[len(self.command) :])}\n".encode())
                log.flush()
                proc = subprocess.Popen(
                    argv,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=env,
                    start_new_session=True,  # its own process group: cancel reaches data-loader workers too
                )
        except OSError as exc:
            self._update(
                job.id, state=JobState.FAILED.value, error=f"could not start: {exc}", finished_at=time.time()
            )
            return
        self._procs[job.id] = proc
        self._update(
            job.id,
            state=JobState.RUNNING.value,
            pid=proc.pid,
            slot=slot,
            started_at=time.time(),
            attempts=job.attempts + 1,
            resume_next=0,
            finished_at=None,
            returncode=None,
            error=None,
        )
        logger.info("started job %s (pid %d, slot %d)", job.id, proc.pid, slot)

    def _reap(self) -> None:
        with self._lock:
            for job_id, proc in list(self._procs.items()):
                code = proc.poll()
                if code is None:
                    started = self._cancel_at.get(job_id)
                    if started is not None and time.monotonic() - started > self.cancel_grace_s:
                        self._signal(proc, signal.SIGKILL)
                    continue
                del self._procs[job_id]
                cancelled = self._cancel_at.pop(job_id, None) is not None
                if cancelled:
                    state, error = JobState.CANCELLED, None
                elif code == 0:
                    state, error = JobState.SUCCEEDED, None
                else:
                    state, error = JobState.FAILED, self._failure_reason(job_id, code)
                self._update(
                    job_id, state=state.value, returncode=code, pid=None, finished_at=time.time(), error=error
                )
                logger.info("job %s %s (exit code %s)", job_id, state.value, code)

    def _failure_reason(self, job_id: str, code: int) -> str:
        progress = self.read_progress(job_id)
        if progress is not None and progress.last_error:
            return progress.last_error
        text, _ = _read_tail(self.run_dir(job_id) / LOG_NAME, 2000)
        lines = [ln for ln in text.splitlines() if ln.strip()]
        last = lines[-1] if lines else "no output"
        return f"exit code {code}: {last}"

    def _recover(self) -> None:
        rows = self._db.execute(f"{_SELECT} WHERE j.state = ?", (JobState.RUNNING.value,)).fetchall()
        for row in rows:
            job = self._record(row)
            if job.pid is not None and _pid_runs(job.pid, job.run_dir):
                # An orphan of the previous server: stop it so a resume never races a second writer.
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(job.pid, signal.SIGTERM)
            self._update(
                job.id,
                state=JobState.INTERRUPTED.value,
                pid=None,
                finished_at=time.time(),
                error="the server stopped while the job was running; resume it to continue",
            )
            logger.warning("job %s was running when the server stopped: marked interrupted", job.id)

    def _slot_of(self, job_id: str) -> int | None:
        row = self._db.execute("SELECT slot FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else row[0]

    def _update(self, job_id: str, **fields: Any) -> None:
        cols = ", ".join(f"{k} = ?" for k in fields)
        with self._lock:
            self._db.execute(f"UPDATE jobs SET {cols} WHERE id = ?", (*fields.values(), job_id))

    @staticmethod
    def _signal(proc: subprocess.Popen, sig: signal.Signals) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)

    @staticmethod
    def _record(row: sqlite3.Row) -> JobRecord:
        data = dict(row)
        data.pop("seq", None)
        dep_state = data.pop("dep_state", None)
        data["resume_next"] = bool(data["resume_next"])
        waiting = data["state"] == JobState.QUEUED.value and dep_state != JobState.SUCCEEDED.value
        data["waiting_for"] = data["depends_on"] if waiting else None
        return JobRecord.model_validate(data)


def loads_finite(text: str) -> Any:
    """``json.loads`` with NaN and +-Infinity (which ``metrics.jsonl`` of a diverged run can hold) read as
    None: strict JSON, as the API and the browser need, cannot carry them."""
    return json.loads(text, parse_constant=lambda _name: None)


def _read_bytes(path: Path, offset: int) -> bytes:
    """Up to MAX_READ_BYTES of ``path`` from ``offset`` (empty when it does not exist yet)."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, offset))
            return f.read(MAX_READ_BYTES)
    except OSError:
        return b""


def _read_from(path: Path, offset: int) -> tuple[str, int]:
    """Text from ``offset``; a UTF-8 character cut by the read limit or a write in progress is left for
    the next call instead of being replaced by U+FFFD."""
    data = _read_bytes(path, offset)
    decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
    text = decoder.decode(data, final=False)
    pending, _ = decoder.getstate()
    return text, max(0, offset) + len(data) - len(pending)


def _read_tail(path: Path, n_bytes: int) -> tuple[str, int]:
    try:
        size = path.stat().st_size
    except OSError:
        return "", 0
    return _read_from(path, max(0, size - n_bytes))
