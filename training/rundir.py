"""The run directory: the contract between a training job and whoever watches it (torch-free).

Layout (docs/training.md)::

    RUN_DIR/
      config.json      resolved job config (pydantic model dump); a resumed run reloads it
      metrics.jsonl    one JSON object per logged step or evaluation (see :meth:`RunDir.append_metrics`)
      progress.json    :class:`Progress`: state, fraction done, ETA, last error
      checkpoints/     latest.pt (resume) and best.pt (lowest validation metric)
      images/          pretraining only: PNGs with the step in the name (reconstruction grids, latents)
      summary.json     final metrics, written once at the end
      train.log        the job's log lines
      job.log          stdout and stderr of the job's process (written by the job queue's executor)
      job_config.json  the config the job queue validated and passed with --config
      .run.lock        flock held by the job writing the run: a second job on the same RUN_DIR is refused

The dashboard only reads these files while a job runs; jobs write every one of them (JSON and PNG)
atomically (temp file in the same folder + rename) so a reader never sees half a file. Watchers read
them with :meth:`RunDir.read_log_from` / :meth:`RunDir.read_metrics_from` (incrementally, by byte
offset, for streaming) and :meth:`RunDir.current_progress` / :meth:`RunDir.current_summary` (None while
not there yet); non-finite numbers (a diverged loss) come back as None, as strict JSON needs.
"""

from __future__ import annotations

import codecs
import contextlib
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError

from unit_collect.core.store.errors import StoreLockedError
from unit_collect.core.store.lock import WriterLock

log = logging.getLogger(__name__)

JobState = Literal["queued", "running", "done", "failed", "cancelled"]


class Progress(BaseModel):
    """What ``progress.json`` holds."""

    state: JobState = Field("queued", description="queued, running, done, failed or cancelled.")
    fraction: float = Field(0.0, ge=0.0, le=1.0, description="Fraction of the optimiser steps done.")
    step: int = Field(0, ge=0, description="Optimiser steps done.")
    total_steps: int | None = Field(None, ge=0, description="Optimiser steps planned.")
    epoch: int = Field(0, ge=0, description="Current epoch (0-based).")
    eta_s: float | None = Field(None, ge=0.0, description="Estimated seconds to the end.")
    samples_per_s: float | None = Field(None, ge=0.0, description="Recent training throughput.")
    started_at: float | None = Field(None, description="Epoch seconds when this process started the job.")
    updated_at: float = Field(default_factory=time.time, description="Epoch seconds of this write.")
    message: str = Field("", description="Short human-readable status line.")
    last_error: str | None = Field(None, description="The error that failed the job, if any.")
    pid: int | None = Field(None, description="Process id of the job (to cancel it with SIGTERM).")


LOCK_NAME = ".run.lock"  # held by the job writing the run (see RunDir.prepare)
JOB_LOG_NAME = "job.log"
JOB_CONFIG_NAME = "job_config.json"
#: The most one incremental read returns (a client asks again from the offset it got).
MAX_READ_BYTES = 256 * 1024
REPLACED_MESSAGE = "%s held a run that never saved a checkpoint: its files were replaced by this new run"


class RunDirError(RuntimeError):
    """A run directory that cannot be used as asked (e.g. exists without --resume)."""


def plain_json(value: Any) -> Any:
    """``json.dump``'s ``default``: numpy scalars and arrays as plain numbers / lists, paths (and anything
    else) as strings, so files never hold reprs like ``np.str_('ball')``."""
    if hasattr(value, "tolist"):  # numpy scalar or array (and torch tensors)
        return value.tolist()
    return str(value)


def loads_finite(text: str) -> Any:
    """``json.loads`` with NaN and +-Infinity (which ``metrics.jsonl`` of a diverged run can hold) read as
    None: strict JSON, as the API and the browser need, cannot carry them."""
    return json.loads(text, parse_constant=lambda _name: None)


def _read_bytes(path: Path, offset: int, limit: int = MAX_READ_BYTES) -> bytes:
    """Up to ``limit`` bytes of ``path`` from ``offset`` (empty when it does not exist yet)."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, offset))
            return f.read(limit)
    except OSError:
        return b""


def read_text_from(path: Path, offset: int) -> tuple[str, int]:
    """Text of ``path`` from byte ``offset`` and the offset to continue from; a UTF-8 character cut by
    the read limit or a write in progress is left for the next call instead of becoming U+FFFD."""
    data = _read_bytes(path, offset)
    decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
    text = decoder.decode(data, final=False)
    pending, _ = decoder.getstate()
    return text, max(0, offset) + len(data) - len(pending)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temp file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` through a temp file and a rename."""
    text = json.dumps(data, indent=2, default=plain_json) + "\n"
    write_bytes_atomic(path, text.encode())


class RunDir:
    """Paths and readers/writers of one run directory (see the module docstring for the layout)."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._writer_lock: WriterLock | None = None
        #: True when :meth:`prepare` replaced the files of an earlier run that never saved a checkpoint
        #: (the job's train.log, opened later, repeats :data:`REPLACED_MESSAGE`).
        self.replaced_earlier = False

    # --- paths ---
    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def progress_path(self) -> Path:
        return self.path / "progress.json"

    @property
    def summary_path(self) -> Path:
        return self.path / "summary.json"

    @property
    def log_path(self) -> Path:
        return self.path / "train.log"

    @property
    def job_log_path(self) -> Path:
        return self.path / JOB_LOG_NAME

    @property
    def job_config_path(self) -> Path:
        return self.path / JOB_CONFIG_NAME

    @property
    def checkpoints_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def images_dir(self) -> Path:
        return self.path / "images"

    @property
    def latest_checkpoint(self) -> Path:
        return self.checkpoints_dir / "latest.pt"

    @property
    def best_checkpoint(self) -> Path:
        return self.checkpoints_dir / "best.pt"

    def image_path(self, name: str, step: int) -> Path:
        """``images/<name>_step<step:07d>.png``."""
        return self.images_dir / f"{name}_step{step:07d}.png"

    # --- lifecycle ---
    def exists(self) -> bool:
        """True when a job already wrote a config here."""
        return self.config_path.is_file()

    def can_resume(self) -> bool:
        """True when ``--resume`` would continue this run (it saved ``checkpoints/latest.pt``); a run
        stopped before its first checkpoint starts afresh instead (what ``--auto-resume`` does)."""
        return self.latest_checkpoint.is_file()

    def has_checkpoint(self) -> bool:
        """True when the run saved at least one checkpoint (so it holds training worth keeping)."""
        return self.checkpoints_dir.is_dir() and any(self.checkpoints_dir.glob("*.pt"))

    def prepare(self, *, resume: bool) -> None:
        """Create the directories. A run that saved a checkpoint is only continued with ``resume``; one that
        never did (it failed or was stopped during setup) is started afresh, its old files replaced.
        ``images/`` is made by the jobs that write images (pretraining), when they first write one."""
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"--out {self.path} is a file, not a run directory; pick another --out")
        if resume:
            if not self.exists():
                raise RunDirError(f"cannot resume: {self.path} holds no run (no config.json)")
            if not self.latest_checkpoint.is_file():
                raise RunDirError(
                    f"cannot resume: {self.latest_checkpoint} does not exist (the run never saved a "
                    "checkpoint); run the same command without --resume to start it again"
                )
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock()  # before anything is cleared: the folder may be another job's live run
        try:
            if not resume and self.has_checkpoint():
                raise RunDirError(
                    f"{self.path} already holds a run; pass --resume to continue it or pick another --out"
                )
            if not resume and self.exists():
                self._clear()
            self.checkpoints_dir.mkdir(parents=True, exist_ok=True)
        except BaseException:
            self.release()
            raise

    def release(self) -> None:
        """Drop the run directory's lock (the job ended; safe to call twice or without a lock)."""
        if self._writer_lock is not None:
            self._writer_lock.release()

    def _lock(self) -> None:
        """Hold the run directory's one-writer lock until :meth:`release` (the kernel drops it when the
        process ends, even by SIGKILL), so two jobs never write one run at once."""
        if self._writer_lock is None:
            self._writer_lock = WriterLock(
                self.path, name=LOCK_NAME, advice="Wait for that job, or pick another --out."
            )
        try:
            self._writer_lock.acquire()
        except StoreLockedError as exc:
            raise RunDirError(str(exc)) from None

    def _clear(self) -> None:
        """Remove the files of a run that never saved a checkpoint (anything else in the folder stays)."""
        for f in (self.config_path, self.metrics_path, self.progress_path, self.summary_path, self.log_path):
            f.unlink(missing_ok=True)
        for d in (self.checkpoints_dir, self.images_dir):
            shutil.rmtree(d, ignore_errors=True)
        self.replaced_earlier = True
        log.warning(REPLACED_MESSAGE, self.path)

    # --- config ---
    def write_config(self, config: BaseModel) -> None:
        write_json_atomic(self.config_path, config.model_dump(mode="json"))

    def read_config(self) -> dict[str, Any]:
        return json.loads(self.config_path.read_text())

    # --- metrics ---
    def append_metrics(self, record: dict[str, Any]) -> None:
        """Append one JSON line: keys like ``step``, ``epoch``, ``kind`` ('train'/'eval'), losses, ``lr``,
        ``samples_per_s``, eval metrics, and ``time`` (epoch s, added when absent)."""
        record = {"time": round(time.time(), 3), **record}
        with self.metrics_path.open("a") as f:
            f.write(json.dumps(record, default=plain_json) + "\n")
            f.flush()

    def read_metrics(self) -> list[dict[str, Any]]:
        """Every complete line of metrics.jsonl (a torn last line from a killed job is skipped)."""
        if not self.metrics_path.is_file():
            return []
        out = []
        for line in self.metrics_path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    def truncate_metrics(self, after_step: int) -> None:
        """Drop metric lines logged after ``after_step`` (a resumed run repeats those steps)."""
        kept = [m for m in self.read_metrics() if int(m.get("step", 0)) <= after_step]
        tmp = self.metrics_path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(m) + "\n" for m in kept))
        os.replace(tmp, self.metrics_path)

    # --- progress and summary ---
    def write_progress(self, progress: Progress) -> None:
        write_json_atomic(self.progress_path, progress.model_dump(mode="json"))

    def read_progress(self) -> Progress | None:
        if not self.progress_path.is_file():
            return None
        return Progress.model_validate_json(self.progress_path.read_text())

    def write_summary(self, summary: dict[str, Any]) -> None:
        write_json_atomic(self.summary_path, summary)

    def read_summary(self) -> dict[str, Any] | None:
        if not self.summary_path.is_file():
            return None
        return json.loads(self.summary_path.read_text())

    # --- watching a run (the dashboard, the job queue) ---
    def read_log_from(self, offset: int = 0) -> tuple[str, int]:
        """``job.log`` from byte ``offset`` (at most 256 KiB) and the offset to continue from."""
        return read_text_from(self.job_log_path, offset)

    def log_tail(self, n_bytes: int = 2000) -> str:
        """The last ``n_bytes`` of ``job.log`` (empty when there is none)."""
        try:
            size = self.job_log_path.stat().st_size
        except OSError:
            return ""
        return read_text_from(self.job_log_path, max(0, size - n_bytes))[0]

    def read_metrics_from(self, offset: int = 0) -> tuple[list[dict[str, Any]], int]:
        """Complete ``metrics.jsonl`` records from byte ``offset`` and the offset to continue from; a
        line still being written waits for the next call, non-finite numbers are None."""
        data = _read_bytes(self.metrics_path, offset)
        complete = data[: data.rfind(b"\n") + 1]
        records = []
        for line in complete.decode(errors="replace").splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                item = loads_finite(line)
                if isinstance(item, dict):
                    records.append(item)
        return records, max(0, offset) + len(complete)

    def current_summary(self) -> dict[str, Any] | None:
        """``summary.json`` (non-finite numbers as None), or None before it is complete."""
        try:
            summary = loads_finite(self.summary_path.read_text())
        except (OSError, ValueError):  # not there yet, or being written: the next poll has it
            return None
        return summary if isinstance(summary, dict) else None

    def current_progress(self) -> Progress | None:
        """``progress.json``, or None before it exists (or while unreadable)."""
        try:
            return self.read_progress()
        except (OSError, ValidationError):
            return None
