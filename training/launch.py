"""How a training process is started and how it ends (torch-free): exit codes and the torchrun launcher.

Exit codes of every training command (``unit-collect train KIND``), which the job queue and its
executors read: :data:`EXIT_DONE` 0, :data:`EXIT_FAILED` 1 (``progress.json`` says why),
:data:`EXIT_USAGE` 2 (bad arguments or input, nothing trained), :data:`EXIT_CANCELLED` 3 (stopped by
SIGTERM/SIGINT after a checkpoint: resumable).

``--nproc-per-node N`` runs the same command as N worker processes under torchrun
(:func:`run_under_torchrun`). The rendezvous is

- **standalone** (one machine, torchrun picks a free port) when not inside a SLURM job step, and
- **from the SLURM environment** inside an ``srun`` step (:meth:`Rendezvous.from_slurm`): one torchrun
  per node (``srun --ntasks-per-node=1``), ``--nnodes=$SLURM_NNODES --node-rank=$SLURM_NODEID``, c10d
  on ``MASTER_ADDR:MASTER_PORT`` (exported by the batch script; else the job's first node and a port
  derived from the job id), ``--rdzv-id=$SLURM_JOB_ID``.

Only rank 0 writes the run directory (``training.trainer.open_run``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from training.rundir import RunDir

EXIT_DONE = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_CANCELLED = 3

#: The environment variable torchrun sets in its workers (a worker never relaunches itself).
WORKER_MARK = "LOCAL_RANK"
#: First port of the range a SLURM rendezvous derives its port from when MASTER_PORT is not set.
DERIVED_PORT_BASE = 29500
DERIVED_PORT_SPAN = 20000


class LaunchError(RuntimeError):
    """A launch that cannot work as asked (e.g. several tasks per node, each with its own torchrun)."""


def strip_option(argv: Sequence[str], name: str) -> list[str]:
    """``argv`` without ``name VALUE`` / ``name=VALUE`` (e.g. ``--nproc-per-node``)."""
    out: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
        elif arg == name:
            skip = True
        elif not arg.startswith(name + "="):
            out.append(arg)
    return out


@dataclass(frozen=True)
class Rendezvous:
    """Where the torchrun agents of a multi-node job meet (c10d)."""

    nnodes: int
    node_rank: int
    endpoint: str
    run_id: str

    @classmethod
    def from_slurm(cls, env: Mapping[str, str] = os.environ) -> Rendezvous | None:
        """The rendezvous of a SLURM job step, or None outside one (standalone then).

        Raises :class:`LaunchError` when the step runs several tasks on a node: each would start its
        own torchrun; one task per node (``srun --ntasks-per-node=1``) with ``--nproc-per-node N`` is
        the layout this launcher supports.
        """
        if "SLURM_STEP_ID" not in env or "SLURM_NNODES" not in env or "SLURM_JOB_ID" not in env:
            return None
        nnodes = int(env["SLURM_NNODES"])
        ntasks = int(env.get("SLURM_NTASKS", nnodes))
        if ntasks != nnodes:
            raise LaunchError(
                f"this SLURM step runs {ntasks} tasks on {nnodes} node(s): run one task per node "
                "(srun --ntasks-per-node=1) and give --nproc-per-node the processes per node"
            )
        addr = env.get("MASTER_ADDR") or _first_host(env.get("SLURM_JOB_NODELIST", ""))
        port = env.get("MASTER_PORT") or str(DERIVED_PORT_BASE + int(env["SLURM_JOB_ID"]) % DERIVED_PORT_SPAN)
        return cls(nnodes, int(env.get("SLURM_NODEID", "0")), f"{addr}:{port}", env["SLURM_JOB_ID"])

    def args(self) -> list[str]:
        return [
            f"--nnodes={self.nnodes}",
            f"--node-rank={self.node_rank}",
            "--rdzv-backend=c10d",
            f"--rdzv-endpoint={self.endpoint}",
            f"--rdzv-id={self.run_id}",
        ]


def _first_host(nodelist: str) -> str:
    """The first host of a SLURM node list (``scontrol show hostnames`` expands ``node[1-4]``)."""
    if not nodelist:
        return "127.0.0.1"
    out = subprocess.run(
        ["scontrol", "show", "hostnames", nodelist], capture_output=True, text=True, check=False
    )
    hosts = out.stdout.split()
    return hosts[0] if out.returncode == 0 and hosts else nodelist.split(",")[0]


def torchrun_command(nproc: int, worker: Sequence[str], rendezvous: Rendezvous | None) -> list[str]:
    """torchrun's argv: ``nproc`` processes per node, each running the command ``worker`` (full argv)."""
    where = ["--standalone"] if rendezvous is None else rendezvous.args()
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        *where,
        f"--nproc-per-node={nproc}",
        "--no-python",
        *worker,
    ]


def is_worker(env: Mapping[str, str] = os.environ) -> bool:
    """True inside a torchrun worker (which runs the job itself, never torchrun again)."""
    return WORKER_MARK in env


def run_under_torchrun(
    nproc: int, worker: Sequence[str], out: Path, *, env: Mapping[str, str] | None = None
) -> int:
    """Run ``worker`` as ``nproc`` processes under torchrun and return the job's exit code.

    torchrun's own status says only "a worker failed", so the code comes from what rank 0 wrote:
    ``progress.json`` of ``out`` saying cancelled (after this launch began) is :data:`EXIT_CANCELLED`,
    as is a stop signal that reached this process (forwarded to torchrun, which passes it to the workers).
    """
    env = dict(os.environ if env is None else env)
    cmd = torchrun_command(nproc, worker, Rendezvous.from_slurm(env))
    print("launching: " + " ".join(cmd), file=sys.stderr, flush=True)
    started = time.time()
    proc = subprocess.Popen(cmd, env=env)
    stopped: list[int] = []

    def forward(signum: int, _frame: Any) -> None:
        stopped.append(signum)
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signum)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        code = proc.wait()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return exit_code_of_run(code, out, since=started, signalled=bool(stopped))


def exit_code_of_run(code: int, out: Path, *, since: float, signalled: bool) -> int:
    """The job's exit code from a launcher's (torchrun's) ``code`` and the run's ``progress.json``."""
    if code == EXIT_DONE:
        return EXIT_DONE
    try:
        progress = RunDir(out).read_progress()
    except (OSError, ValueError, ValidationError):
        progress = None
    fresh = progress is not None and progress.updated_at >= since
    if (fresh and progress.state == "cancelled") or signalled:
        return EXIT_CANCELLED
    return EXIT_FAILED
