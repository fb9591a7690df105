"""The SLURM executor: each launch is a batch job submitted with ``sbatch`` (no other dependency).

Every launch writes ``RUN_DIR/slurm/launch-N.sbatch`` (:func:`batch_script`) and submits it; the batch
job runs the training command with ``srun`` (one task per node, ``--nproc-per-node`` for several
processes, torchrun's rendezvous from the SLURM environment: :mod:`training.launch`), its output appended
to ``RUN_DIR/job.log``, which the dashboard streams with ``progress.json`` as for local jobs (the run
directory is on a filesystem both sides see: :meth:`SlurmExecutor.check_paths`).

- **States** come from ``squeue`` (pending with its reason, running), and for ended jobs from
  ``scontrol``/``sacct`` and the exit record the batch script writes (``slurm/exit-JOBID``: the
  training command's exit code and what stopped it); :func:`ended` maps them onto the queue's states
  (COMPLETED succeeded, TIMEOUT timeout, PREEMPTED preempted, NODE_FAIL node_fail, ...).
- **Cancel**: the training step gets SIGTERM (``scancel --signal=TERM``: it checkpoints and exits 3),
  the job is killed (``scancel``) when it lingers past the grace period or has not started training.
- **Time limit**: ``--signal=B:USR1@N`` makes the batch shell stop the step N seconds early (the
  trainer checkpoints); SLURM's own SIGTERM at the limit does the same. Either way the job is shown as
  ``timeout`` and resumes from its checkpoint.
- **Preemption / node failure**: with ``--requeue`` the cluster requeues the job (the same job id; it
  shows ``queued`` again and its rerun continues with ``--auto-resume``); without, it ends
  ``preempted`` / ``node_fail``, resumable by hand.
- **Restarts** of the dashboard: cluster jobs keep running and are followed again (:meth:`adopt`).
"""

from __future__ import annotations

import logging
import shlex
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from training.launch import EXIT_CANCELLED, EXIT_DONE
from training.rundir import RunDir, write_bytes_atomic
from unit_collect.app.jobs.executor import (
    Executor,
    Launch,
    Observation,
    Started,
    check_shared,
    failure_reason,
)
from unit_collect.app.jobs.records import JobRecord, JobState
from unit_collect.app.jobs.resources import SlurmResources
from unit_collect.app.jobs.slurm_client import Accounting, SlurmClient

logger = logging.getLogger(__name__)

#: squeue states of a job that waits (to start again); everything else not final is running.
PENDING = frozenset({"PENDING", "CONFIGURING", "REQUEUED", "REQUEUE_FED", "REQUEUE_HOLD", "RESV_DEL_HOLD"})
RUNNING = frozenset({"RUNNING", "COMPLETING", "SUSPENDED", "STOPPED", "SIGNALING", "STAGE_OUT", "RESIZING"})
#: Final SLURM states that the cluster caused, as the queue's states.
CLUSTER_STATES = {
    "TIMEOUT": JobState.TIMEOUT,
    "DEADLINE": JobState.TIMEOUT,
    "PREEMPTED": JobState.PREEMPTED,
    "NODE_FAIL": JobState.NODE_FAIL,
    "BOOT_FAIL": JobState.NODE_FAIL,
}
CLUSTER_WORDS = {
    JobState.TIMEOUT: "the cluster stopped it at its time limit",
    JobState.PREEMPTED: "the cluster preempted it for another job (not requeued)",
    JobState.NODE_FAIL: "a node of the job failed",
}
#: The batch script's record of how the training command ended (read when SLURM forgot the job).
EXIT_RECORD = "exit-{job_id}"
#: Written when the queue cancels the job, so that its end reads as cancelled even after a restart.
CANCEL_MARK = "cancel-{job_id}"
#: The note a pending job carries once the cluster put it back in the queue (preemption, node failure).
_REQUEUED = "requeued by the cluster"


class SlurmSettings(BaseModel):
    """The ``slurm:`` section of the executor config file."""

    model_config = ConfigDict(extra="forbid")

    shared_roots: list[Path] = Field(
        min_length=1,
        description="Folders that this machine and the compute nodes see at the same path; datasets, "
        "runs and the interpreter must be under one.",
    )
    python: Path | None = Field(
        None, description="The Python the nodes run (a venv on the shared filesystem); default: this one."
    )
    setup: list[str] = Field(
        default_factory=list, description="Shell lines run in the job before training (module load ...)."
    )
    poll_s: float = Field(5.0, ge=0.2, le=600, description="Seconds between squeue calls.")
    cancel_grace_s: float = Field(
        30.0, gt=0, le=3600, description="Seconds after a cancel's SIGTERM before the job is killed."
    )
    defaults: SlurmResources = Field(default_factory=SlurmResources, description="A job's default resources.")


class SlurmExecutor(Executor):
    """Jobs on a SLURM cluster through ``sbatch`` (see the module docstring)."""

    name = "slurm"
    resources_model = SlurmResources

    def __init__(self, settings: SlurmSettings, client: SlurmClient | None = None) -> None:
        self.settings = settings
        self.client = client or SlurmClient()
        self.python = Path(settings.python) if settings.python else Path(sys.executable)
        self._last_poll = 0.0
        self._escalated: set[str] = set()
        if settings.python is None:  # this environment (the venv) must be one the nodes can run
            where = "the SLURM compute nodes"
            check_shared({"this Python environment": Path(sys.prefix)}, self.shared_roots, where=where)

    @property
    def capacity(self) -> None:
        return None

    @property
    def shared_roots(self) -> list[Path]:
        return list(self.settings.shared_roots)

    def default_resources(self) -> dict:
        return self.settings.defaults.model_dump(mode="json", exclude_none=True)

    def train_command(self) -> list[str]:
        return [str(self.python), "-m", "unit_collect.app.cli"]

    def check_paths(self, paths: Mapping[str, Path]) -> None:
        check_shared(paths, self.shared_roots, where="the SLURM compute nodes")

    # --- launch -------------------------------------------------------------------------------------

    def start(self, launch: Launch, slot: int | None) -> Started:
        resources = SlurmResources.model_validate(launch.resources or self.default_resources())
        folder = launch.run_dir / "slurm"
        folder.mkdir(parents=True, exist_ok=True)
        attempt = len(list(folder.glob("launch-*.sbatch"))) + 1
        script = folder / f"launch-{attempt}.sbatch"
        write_bytes_atomic(script, batch_script(launch, resources, self.settings.setup).encode())
        with open(launch.run_dir / "job.log", "ab") as log:
            log.write(f"\n$ {launch.display}\n".encode())
        job_id = self.client.submit(script)
        logger.info("submitted %s as SLURM job %s", launch.job_id, job_id)
        return Started(external_id=job_id)

    # --- watching -----------------------------------------------------------------------------------

    def observe(self, jobs: Sequence[JobRecord]) -> dict[str, Observation]:
        if time.monotonic() - self._last_poll < self.settings.poll_s:
            return {}
        self._last_poll = time.monotonic()
        mine = {j.external_id: j for j in jobs if j.external_id}
        if not mine:
            return {}
        listed = self.client.queue(list(mine))
        out: dict[str, Observation] = {}
        for slurm_id, job in mine.items():
            entry = listed.get(slurm_id)
            cancelled = _cancel_mark(job).is_file()
            if entry is not None and entry.state in PENDING:
                # Said from the poll that sees the running job pending again until it runs again.
                was_requeued = job.state == JobState.RUNNING or _REQUEUED in (job.cluster_state or "")
                requeued = f", {_REQUEUED}" if was_requeued else ""
                out[job.id] = Observation("pending", detail=f"{entry.state} ({entry.reason}){requeued}")
            elif entry is not None and entry.state in RUNNING:
                self._escalate(job, cancelled)
                out[job.id] = Observation("running", detail=f"{entry.state} on {entry.nodes}")
            else:
                record = self.client.accounting(slurm_id)
                out[job.id] = ended(job, record, _exit_record(job), cancelled=cancelled)
        return out

    def _escalate(self, job: JobRecord, cancelled: bool) -> None:
        """Kill a cancelled job that still runs after the grace period (it ignored or missed SIGTERM)."""
        if not cancelled or job.external_id in self._escalated:
            return
        asked = _cancel_mark(job).stat().st_mtime
        if time.time() - asked > self.settings.cancel_grace_s:
            self._escalated.add(job.external_id or "")
            self.client.cancel(job.external_id or "")

    def stop(self, job: JobRecord) -> None:
        if not job.external_id:
            return
        mark = _cancel_mark(job)
        mark.parent.mkdir(parents=True, exist_ok=True)
        mark.write_text(f"{time.time():.3f}\n")
        self._last_poll = 0.0  # the next observation comes at once
        if job.state == JobState.RUNNING and self.client.has_steps(job.external_id):
            self.client.cancel(job.external_id, signal="TERM")  # the trainer checkpoints and exits 3
        else:
            self.client.cancel(job.external_id)  # nothing trains yet: end it now

    def adopt(self, job: JobRecord) -> bool:
        return job.external_id is not None


#: What slurmstepd writes into the job's output when it kills a job over its memory (no cgroups).
MEMORY_KILL = "exceeded job memory limit"


def ended(
    job: JobRecord, record: Accounting | None, exit_record: tuple[int, str] | None, *, cancelled: bool
) -> Observation:
    """The queue's end of a SLURM job from what the cluster says (``record``), what the batch script
    recorded (``exit_record``: exit code and stop reason) and whether the queue cancelled it."""
    state = record.state if record is not None else None
    code = exit_record[0] if exit_record is not None else (record.exit_code if record is not None else None)
    stop = exit_record[1] if exit_record is not None else "none"
    slurm_job = f"SLURM job {job.external_id}"

    def end(to: JobState, error: str | None = None) -> Observation:
        return Observation("ended", state=to, returncode=code, detail=state, error=error)

    if cancelled:
        return end(JobState.CANCELLED)
    if state in CLUSTER_STATES or (stop == "time_limit" and state != "COMPLETED"):
        to = CLUSTER_STATES.get(state or "", JobState.TIMEOUT)
        return end(to, f"{CLUSTER_WORDS[to]} ({slurm_job}); resume continues from its last checkpoint")
    if state == "CANCELLED" or (code == EXIT_CANCELLED and stop == "term"):
        return end(JobState.CANCELLED, f"cancelled on the cluster ({slurm_job}), not by the dashboard")
    if state == "COMPLETED" or (state is None and code == EXIT_DONE):
        return end(JobState.SUCCEEDED)
    if record is None and exit_record is None:
        return end(
            JobState.FAILED,
            f"{slurm_job} is unknown to squeue, scontrol and sacct and left no exit record: it was "
            "killed before its end (see job.log); resume it",
        )
    if state == "OUT_OF_MEMORY" or MEMORY_KILL in RunDir(job.run_dir).log_tail().lower():
        return end(JobState.FAILED, f"out of memory: the cluster killed {slurm_job} over its memory limit")
    return end(JobState.FAILED, failure_reason(Path(job.run_dir), code))


def _cancel_mark(job: JobRecord) -> Path:
    return Path(job.run_dir) / "slurm" / CANCEL_MARK.format(job_id=job.external_id)


def _exit_record(job: JobRecord) -> tuple[int, str] | None:
    """``(exit code, stop reason)`` the batch script wrote for this SLURM job, or None."""
    path = Path(job.run_dir) / "slurm" / EXIT_RECORD.format(job_id=job.external_id)
    try:
        code, reason = path.read_text().split()[:2]
        return int(code), reason
    except (OSError, ValueError):
        return None


def batch_script(launch: Launch, resources: SlurmResources, setup: Sequence[str] = ()) -> str:
    """The sbatch script of one launch (see the module docstring); every path and argument is quoted."""
    run = launch.run_dir
    argv = list(launch.argv)
    if "--auto-resume" not in argv:
        argv.append("--auto-resume")  # a requeued job runs this script again: continue, not restart
    distributed = resources.nodes * resources.processes > 1
    if distributed:
        argv += ["--nproc-per-node", str(resources.processes)]
    q = shlex.quote
    cpus = f" --cpus-per-task={resources.cpus_per_task}" if resources.cpus_per_task else ""
    lines = [
        "#!/bin/bash",
        f"#SBATCH --job-name={q('unit-' + launch.job_id)}",
        f"#SBATCH --output={q(str(run / 'job.log'))}",
        "#SBATCH --open-mode=append",
        *resources.sbatch_lines(),
        f"# Written by unit-collect for job {launch.job_id} ({launch.name}); docs/cluster.md.",
        "set -u",
        f"RUN={q(str(run))}",
        'stop_reason=none; step=""',
        # The training step (srun) checkpoints on SIGTERM; the batch shell only records why it stops.
        'on_stop() { stop_reason=$1; if [ -z "$step" ]; then',
        '  echo "unit-collect: stopped ($1) before training"; exit 143; fi; }',
        'trap \'on_stop time_limit; echo "unit-collect: time limit near, stopping for a checkpoint"; '
        'scancel --signal=TERM "$SLURM_JOB_ID"\' USR1',
        "trap 'on_stop term' TERM",
        *setup,
        "export PYTHONUNBUFFERED=1",
        'echo "unit-collect: SLURM job $SLURM_JOB_ID on $SLURM_JOB_NODELIST"'
        ' "(restart ${SLURM_RESTART_COUNT:-0})"',
    ]
    if distributed:
        lines += [
            'MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)',
            f'MASTER_PORT=$({q(argv[0])} -c \'import socket; s = socket.socket(); s.bind(("", 0)); '
            "print(s.getsockname()[1])')",
            "export MASTER_ADDR MASTER_PORT",
        ]
    lines += [
        # srun does not pass the job's --cpus-per-task on to its step (SLURM >= 22.05): say it again.
        f"srun --ntasks-per-node=1 --kill-on-bad-exit=1{cpus} {shlex.join(argv)} &",
        "step=$!",
        # wait returns early (> 128) when a trapped signal arrives: wait again until the step is gone.
        'wait "$step"; code=$?',
        'while kill -0 "$step" 2>/dev/null; do wait "$step"; code=$?; done',
        'mkdir -p "$RUN/slurm"',
        'echo "$code $stop_reason" > "$RUN/slurm/.exit-$SLURM_JOB_ID.tmp"',
        'mv "$RUN/slurm/.exit-$SLURM_JOB_ID.tmp" "$RUN/slurm/exit-$SLURM_JOB_ID"',
        'exit "$code"',
    ]
    return "\n".join(lines) + "\n"


__all__ = ["SlurmExecutor", "batch_script", "ended"]
