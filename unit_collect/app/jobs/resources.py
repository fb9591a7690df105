"""What a cluster job asks for: :class:`SlurmResources`, validated before anything is submitted.

The fields become ``#SBATCH`` lines (:meth:`SlurmResources.sbatch_lines`); the dashboard's form is built
from this model's JSON schema and the CLI's ``--slurm-partition``, ``--gpus``, ``--nodes``, ``--time`` ...
fill the same fields, over the defaults of the executor config file (docs/cluster.md).
"""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: A SLURM name (partition, account, QOS): letters, digits, ``_ . -``; partitions may list several.
_NAME = r"^[A-Za-z0-9_.\-]+(,[A-Za-z0-9_.\-]+)*$"
Name = Annotated[str, Field(pattern=_NAME, max_length=128)]
#: Options the executor writes itself (the log file, the job's signals): an extra line may not change them.
RESERVED_OPTIONS = frozenset(
    {
        "--output",
        "-o",
        "--error",
        "-e",
        "--open-mode",
        "--job-name",
        "-J",
        "--wrap",
        "--parsable",
        "--signal",
        "--nodes",
        "-N",
        "--ntasks-per-node",
        "--ntasks",
        "-n",
        "--requeue",
        "--no-requeue",
    }
)
_TIME = re.compile(
    r"^(?:(?P<d>\d+)-(?P<dh>\d+)(?::(?P<dm>\d+)(?::(?P<ds>\d+))?)?"  # D-H, D-H:M, D-H:M:S
    r"|(?P<h>\d+):(?P<m>\d+):(?P<s>\d+)"  # H:M:S
    r"|(?P<mm>\d+):(?P<ss>\d+)"  # M:S
    r"|(?P<minutes>\d+))$"  # minutes
)


def time_limit_seconds(text: str) -> int:
    """Seconds of a SLURM time limit (``minutes``, ``M:S``, ``H:M:S``, ``D-H``, ``D-H:M``, ``D-H:M:S``).

    Raises ValueError naming the accepted forms."""
    m = _TIME.match(text.strip())
    if m is None:
        raise ValueError(
            f"time limit {text!r} is not a SLURM time: give minutes (90), M:S, H:M:S (4:00:00), "
            "D-H (1-12), D-H:M or D-H:M:S"
        )
    g = {k: int(v) for k, v in m.groupdict().items() if v is not None}
    if "d" in g:
        seconds = g["d"] * 86400 + g["dh"] * 3600 + g.get("dm", 0) * 60 + g.get("ds", 0)
    elif "h" in g:
        seconds = g["h"] * 3600 + g["m"] * 60 + g["s"]
    elif "mm" in g:
        seconds = g["mm"] * 60 + g["ss"]
    else:
        seconds = g["minutes"] * 60
    if seconds <= 0:
        raise ValueError(f"time limit {text!r} must be longer than 0")
    return seconds


class SlurmResources(BaseModel):
    """A SLURM job's resources (each ``None``: the cluster's default)."""

    model_config = ConfigDict(extra="forbid")

    partition: Name | None = Field(None, description="Partition (sbatch --partition).")
    nodes: int = Field(1, ge=1, le=1024, description="Nodes; several run one torchrun per node.")
    gpus_per_node: int = Field(0, ge=0, le=64, description="GPUs per node (sbatch --gpus-per-node).")
    processes_per_node: int | None = Field(
        None,
        ge=1,
        le=256,
        description="Training processes per node (torchrun --nproc-per-node); default: one per GPU, "
        "else 1. Over 1 process in all, the job runs distributed (DDP; gloo on CPUs).",
    )
    cpus_per_task: int | None = Field(
        None, ge=1, le=1024, description="CPUs of each node's task (its torchrun and workers)."
    )
    mem: str | None = Field(
        None, pattern=r"^\d+[KMGT]?$", description="Memory per node, e.g. 32G (sbatch --mem)."
    )
    time: str | None = Field(
        None, description="Time limit: minutes, M:S, H:M:S (4:00:00), D-H, D-H:M or D-H:M:S."
    )
    account: Name | None = Field(None, description="Account to charge (sbatch --account).")
    qos: Name | None = Field(None, description="Quality of service (sbatch --qos).")
    requeue: bool = Field(
        True,
        description="Let the cluster requeue the job after a preemption or node failure (it resumes from "
        "its checkpoint); off: it ends as preempted / node_fail, resumable by hand.",
    )
    signal_before_limit_s: int = Field(
        120,
        ge=0,
        le=86400,
        description="Stop the job this many seconds before its time limit so that it checkpoints in time "
        "(sbatch --signal; SLURM may send it up to a minute early); 0: only SLURM's own SIGTERM at the "
        "limit.",
    )
    extra_sbatch: list[Annotated[str, Field(max_length=300)]] = Field(
        default_factory=list,
        max_length=32,
        description="More sbatch options, one per line, e.g. --constraint=a100 (written as #SBATCH lines).",
    )

    @field_validator("time")
    @classmethod
    def _time(cls, value: str | None) -> str | None:
        if value is not None:
            time_limit_seconds(value)
        return value

    @field_validator("extra_sbatch")
    @classmethod
    def _extra(cls, lines: list[str]) -> list[str]:
        out = []
        for line in lines:
            text = line.strip().removeprefix("#SBATCH").strip()
            if not text.startswith("-") or any(c in text for c in "\n\r\0"):
                raise ValueError(f"{line!r}: give one sbatch option per line, e.g. --constraint=a100")
            option = text.split("=", 1)[0].split()[0]
            if option in RESERVED_OPTIONS:
                raise ValueError(f"{option} is set by unit-collect itself (docs/cluster.md); drop it")
            out.append(text)
        return out

    @model_validator(mode="after")
    def _signal_fits(self) -> SlurmResources:
        if self.time is not None and self.signal_before_limit_s >= time_limit_seconds(self.time):
            raise ValueError(
                f"signal_before_limit_s ({self.signal_before_limit_s}) must be shorter than the time limit "
                f"{self.time}; use 0 for a short job"
            )
        return self

    @property
    def processes(self) -> int:
        """Training processes per node."""
        return self.processes_per_node or max(1, self.gpus_per_node)

    def sbatch_lines(self) -> list[str]:
        """The options as ``#SBATCH`` lines (those not given are left to the cluster's defaults)."""
        opts = [f"--nodes={self.nodes}", "--ntasks-per-node=1"]
        for flag, value in (
            ("--partition", self.partition),
            ("--cpus-per-task", self.cpus_per_task),
            ("--mem", self.mem),
            ("--time", self.time),
            ("--account", self.account),
            ("--qos", self.qos),
        ):
            if value is not None:
                opts.append(f"{flag}={value}")
        if self.gpus_per_node:
            opts.append(f"--gpus-per-node={self.gpus_per_node}")
        opts.append("--requeue" if self.requeue else "--no-requeue")
        if self.signal_before_limit_s:
            # To the batch shell only (B:), which stops the training step and records why.
            opts.append(f"--signal=B:USR1@{self.signal_before_limit_s}")
        opts += self.extra_sbatch
        return [f"#SBATCH {o}" for o in opts]
