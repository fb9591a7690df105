"""The local executor (the default): each job is a subprocess of this machine, one per slot.

- **Slots.** At most one job per slot runs at a time; a slot is a GPU id (exported as
  ``CUDA_VISIBLE_DEVICES``) or an anonymous CPU slot.
- **Launch.** The training command's argv (never a shell string), in its own process group, stdout and
  stderr appended to ``<run_dir>/job.log`` after a header line with the command as a user would type it.
- **Priority.** Jobs run at niceness ``nice`` (default :data:`LOCAL_JOB_NICE`): the machine that trains
  is often the rig's, and a job must leave the CPU to capture, the recorder and the dashboard when they
  need it (it still gets every cycle they leave). A GPU job loses nothing that matters by it.
- **Stop** sends SIGTERM to the job's process group (the trainer saves a checkpoint and exits 3, and
  data-loader workers get it too), then SIGKILL after the grace period.
- **Restarts.** A job cannot outlive the server that started it: when the server closes, its running
  jobs get SIGTERM; one found running after a crash is stopped (:func:`stop_orphan`) and interrupted.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from unit_collect.app.jobs.executor import Executor, Launch, Observation, Started, outcome_of_exit
from unit_collect.app.jobs.records import JobRecord, JobState

logger = logging.getLogger(__name__)

#: Niceness of local jobs unless the executor config says otherwise (``local: {nice: N}``).
LOCAL_JOB_NICE = 10


class LocalExecutor(Executor):
    """Subprocesses on this machine, one job per slot (see the module docstring)."""

    name = "local"

    def __init__(
        self,
        slots: Sequence[str | None] | None = None,
        *,
        cancel_grace_s: float = 10.0,
        nice: int = LOCAL_JOB_NICE,
    ) -> None:
        self.slots: list[str | None] = list(slots) if slots else [None]
        self.cancel_grace_s = cancel_grace_s
        self.nice = nice
        self._procs: dict[str, subprocess.Popen] = {}
        self._slot_of: dict[str, int] = {}
        self._stop_at: dict[str, float] = {}

    @property
    def capacity(self) -> int:
        return len(self.slots)

    def free_slots(self) -> list[int]:
        """Slot indexes no running job holds, lowest first."""
        busy = set(self._slot_of.values())
        return [i for i in range(len(self.slots)) if i not in busy]

    def check_paths(self, paths: Mapping[str, Path]) -> None:
        """Local jobs see every path of this machine."""

    def start(self, launch: Launch, slot: int | None) -> Started:
        slot = self.free_slots()[0] if slot is None else slot
        env = {**os.environ, **launch.env, "PYTHONUNBUFFERED": "1"}
        gpu = self.slots[slot]
        if gpu is not None:
            env["CUDA_VISIBLE_DEVICES"] = gpu
        with open(launch.run_dir / "job.log", "ab") as log:
            log.write(f"\n$ {launch.display}\n".encode())
            log.flush()
            proc = subprocess.Popen(
                launch.argv,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,  # its own process group: a stop reaches data-loader workers too
            )
        if self.nice:
            # Linux sets the niceness of the job's main thread, still starting its interpreter: the
            # threads and processes it makes later (torch's, data loaders) inherit it.
            with contextlib.suppress(OSError):  # gone already: observe() reports its exit
                os.setpriority(os.PRIO_PROCESS, proc.pid, self.nice)
        self._procs[launch.job_id] = proc
        self._slot_of[launch.job_id] = slot
        return Started(external_id=None, pid=proc.pid, slot=slot)

    def observe(self, jobs: Sequence[JobRecord]) -> dict[str, Observation]:
        out: dict[str, Observation] = {}
        for job in jobs:
            proc = self._procs.get(job.id)
            if proc is None:  # not launched by this server (adopt said no): nothing to follow
                out[job.id] = Observation(
                    "ended", state=JobState.INTERRUPTED, error="the job's process is not this server's"
                )
                continue
            code = proc.poll()
            if code is None:
                asked = self._stop_at.get(job.id)
                if asked is not None and time.monotonic() - asked > self.cancel_grace_s:
                    _signal_group(proc.pid, signal.SIGKILL)
                out[job.id] = Observation("running")
                continue
            del self._procs[job.id]
            self._slot_of.pop(job.id, None)
            stopped = self._stop_at.pop(job.id, None) is not None
            out[job.id] = outcome_of_exit(code, stop_requested=stopped, run_dir=Path(job.run_dir))
        return out

    def stop(self, job: JobRecord) -> None:
        proc = self._procs.get(job.id)
        if proc is not None and job.id not in self._stop_at:
            self._stop_at[job.id] = time.monotonic()
            _signal_group(proc.pid, signal.SIGTERM)

    def shutdown(self, jobs: Iterable[JobRecord]) -> list[str]:
        stopped = []
        for job in jobs:
            proc = self._procs.pop(job.id, None)
            if proc is None:
                continue
            _signal_group(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=self.cancel_grace_s)
            except subprocess.TimeoutExpired:
                _signal_group(proc.pid, signal.SIGKILL)
                proc.wait()
            self._slot_of.pop(job.id, None)
            stopped.append(job.id)
        return stopped


def stop_orphan(job: JobRecord) -> None:
    """SIGTERM a local job's process group left running by a server that died, so that a resume never
    races a second writer (the pid is checked to still be that job's, against pid reuse)."""
    if job.pid is not None and _pid_runs(job.pid, job.run_dir):
        _signal_group(job.pid, signal.SIGTERM)


def _pid_runs(pid: int, run_dir: str) -> bool:
    """Whether ``pid`` is alive and is one of our jobs for ``run_dir`` (guards against pid reuse)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
    return run_dir in cmdline


def _signal_group(pid: int, sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)
