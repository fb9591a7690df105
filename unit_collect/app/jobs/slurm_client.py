"""The SLURM commands the executor uses, run as subprocesses, and their output parsed.

``sbatch --parsable``, ``squeue -h -t all``, ``scontrol show job -o``, ``scancel`` and, where the cluster
keeps accounting, ``sacct`` (for jobs slurmctld has already forgotten: ``MinJobAge``, 300 s by default).
Every command gets the environment of this process (``SLURM_CONF`` names the cluster) and a timeout; a
command that fails raises :class:`~unit_collect.app.jobs.executor.ExecutorError` with SLURM's words.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from unit_collect.app.jobs.executor import ExecutorError

COMMAND_TIMEOUT_S = 60.0
_FIELD = re.compile(r"(?:^|(?<= ))([A-Za-z][A-Za-z0-9_/:]*)=")


def parse_scontrol(line: str) -> dict[str, str]:
    """One ``scontrol show job -o`` record (``Key=Value Key2=Value two ...``) as a dict; a value may hold
    spaces (``Command=``, ``Reason=``), so it ends where the next ``Key=`` begins."""
    text = line.strip()
    matches = list(_FIELD.finditer(text))
    return {
        m.group(1): text[m.end() : (matches[i + 1].start() if i + 1 < len(matches) else len(text))].rstrip()
        for i, m in enumerate(matches)
    }


@dataclass(frozen=True)
class QueueEntry:
    """A job as ``squeue`` lists it."""

    job_id: str
    state: str
    reason: str
    nodes: str


@dataclass(frozen=True)
class Accounting:
    """A finished job as ``scontrol`` (recent jobs) or ``sacct`` (older ones) tells it."""

    state: str
    exit_code: int | None
    signal: int | None
    reason: str
    restarts: int = 0


class SlurmClient:
    """Runs SLURM's client commands (see the module docstring)."""

    def __init__(self, timeout_s: float = COMMAND_TIMEOUT_S) -> None:
        self.timeout_s = timeout_s
        self._sacct: bool | None = None

    def run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        if shutil.which(args[0]) is None:
            raise ExecutorError(
                f"{args[0]} not found: the slurm executor runs SLURM's commands on this machine (a submit "
                "host of the cluster; docs/cluster.md)"
            )
        try:
            done = subprocess.run(list(args), capture_output=True, text=True, timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            raise ExecutorError(f"{args[0]} did not answer within {self.timeout_s:.0f} s") from None
        if check and done.returncode != 0:
            words = (done.stderr.strip() or done.stdout.strip()).splitlines()
            raise ExecutorError(f"{' '.join(args[:2])} failed: {words[-1] if words else done.returncode}")
        return done

    def submit(self, script: Path) -> str:
        """``sbatch --parsable SCRIPT``: the new job's id."""
        out = self.run("sbatch", "--parsable", str(script)).stdout.strip()
        job_id = out.split(";")[0]
        if not job_id.isdigit():
            raise ExecutorError(f"sbatch answered {out!r}, not a job id")
        return job_id

    def queue(self, job_ids: Sequence[str]) -> dict[str, QueueEntry]:
        """``squeue`` of these jobs in every state (finished ones stay listed for ``MinJobAge``)."""
        done = self.run(
            "squeue", "-h", "-t", "all", "-j", ",".join(job_ids), "-o", "%i|%T|%r|%N", check=False
        )
        if done.returncode != 0:
            if "Invalid job id" in done.stderr:
                return {}  # none of them known any more
            raise ExecutorError(f"squeue failed: {done.stderr.strip()}")
        out: dict[str, QueueEntry] = {}
        for line in done.stdout.splitlines():
            parts = line.strip().split("|")
            if len(parts) == 4 and parts[0] in job_ids:
                out[parts[0]] = QueueEntry(*parts)
        return out

    def has_steps(self, job_id: str) -> bool:
        """Whether the job runs a step (``srun``) already, i.e. the training command started."""
        done = self.run("squeue", "-h", "-s", "-j", job_id, "-o", "%i", check=False)
        return any(
            line.strip().startswith(f"{job_id}.") and ".batch" not in line
            for line in done.stdout.splitlines()
        )

    def accounting(self, job_id: str) -> Accounting | None:
        """How the job ended, from ``scontrol`` while slurmctld remembers it, else ``sacct`` where the
        cluster keeps accounting; None when neither knows it."""
        done = self.run("scontrol", "show", "job", "-o", job_id, check=False)
        if done.returncode == 0 and done.stdout.strip():
            info = parse_scontrol(done.stdout.strip().splitlines()[0])
            code, sig = _exit_code(info.get("ExitCode", ""))
            return Accounting(
                info.get("JobState", "UNKNOWN"),
                code,
                sig,
                info.get("Reason", ""),
                int(info.get("Restarts", 0)),
            )
        return self._sacct_record(job_id)

    def _sacct_record(self, job_id: str) -> Accounting | None:
        if self._sacct is False:
            return None
        done = self.run("sacct", "-n", "-P", "-X", "-j", job_id, "-o", "State,ExitCode,Reason", check=False)
        if done.returncode != 0:
            self._sacct = False  # accounting is off on this cluster: do not ask again
            return None
        self._sacct = True
        for line in done.stdout.splitlines():
            state, _, rest = line.partition("|")
            code_text, _, reason = rest.partition("|")
            if state:
                code, sig = _exit_code(code_text)
                return Accounting(state.split()[0], code, sig, reason)
        return None

    def cancel(self, job_id: str, *, signal: str | None = None) -> None:
        """``scancel JOB`` (stop it: SIGTERM, SIGKILL after the cluster's KillWait), or with ``signal``
        only send that signal to the job's steps (the training command), not to its batch shell."""
        args = ["scancel", *([f"--signal={signal}"] if signal else []), job_id]
        self.run(*args)


def _exit_code(text: str) -> tuple[int | None, int | None]:
    """``"3:0"`` -> (3, 0): the batch script's exit code and the signal that ended it."""
    code, _, sig = text.partition(":")
    return (int(code) if code.isdigit() else None, int(sig) if sig.isdigit() else None)
