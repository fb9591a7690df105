"""Where a `unit-collect train` command runs: ``--executor local`` (here, the default) or ``--executor slurm``
(submitted to the cluster with its resources), and `unit-collect bench jobs`.

With ``--executor slurm`` the command resolves and checks the config here (a typo fails at once, with
exit code 2), checks that every path is on a shared root, writes ``OUT/job_config.json`` and submits
``unit-collect train KIND DATASET --out OUT --config OUT/job_config.json`` as a SLURM job (the same batch
job the dashboard submits: :mod:`unit_collect.app.jobs.slurm`). It prints the SLURM job id and returns;
``--wait`` follows the job's log to its end and exits with its code (0 done, 1 failed, 3 stopped:
cancelled, time limit, preempted, node failure, all resumable with ``--resume``). Such a job is not in a
dashboard's queue (the dashboard submits its own).
"""

from __future__ import annotations

import shlex
import sys
import time
from dataclasses import asdict, dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import typer

from training.launch import EXIT_CANCELLED, EXIT_DONE, EXIT_FAILED
from unit_collect.app.cli.job_runner import JobOptions, fail

EXECUTOR_HELP = "Where the job runs: local (this machine) or slurm (docs/cluster.md)."


class ExecutorName(str, Enum):
    local = "local"
    slurm = "slurm"


CONFIG_HELP = (
    "Executor config file (default: $UNIT_COLLECT_EXECUTOR_CONFIG, ~/.config/unit-collect/executor.yaml)."
)

# name, type, typer option: the options of ExecutorOptions, after the job's own in --help.
EXECUTOR_PARAMETERS: tuple[tuple[str, Any, Any], ...] = (
    ("executor", ExecutorName, typer.Option(ExecutorName.local, "--executor", help=EXECUTOR_HELP)),
    ("executor_config", Path | None, typer.Option(None, "--executor-config", help=CONFIG_HELP)),
    ("partition", str | None, typer.Option(None, "--slurm-partition", help="SLURM partition.")),
    ("gpus", int | None, typer.Option(None, "--gpus", min=0, help="GPUs per node (slurm).")),
    ("nodes", int | None, typer.Option(None, "--nodes", min=1, help="Nodes (slurm; one torchrun each).")),
    ("cpus_per_task", int | None, typer.Option(None, "--cpus-per-task", min=1, help="CPUs per node's task.")),
    ("mem", str | None, typer.Option(None, "--mem", help="Memory per node, e.g. 32G (slurm).")),
    ("time", str | None, typer.Option(None, "--time", help="Time limit, e.g. 4:00:00 (slurm).")),
    ("account", str | None, typer.Option(None, "--account", help="SLURM account.")),
    ("qos", str | None, typer.Option(None, "--qos", help="SLURM QOS.")),
    ("sbatch", list[str] | None, typer.Option(None, "--sbatch", help="Extra sbatch option (repeatable).")),
    ("requeue", bool | None, typer.Option(None, "--requeue/--no-requeue", help="Requeue on preemption.")),
    ("wait", bool, typer.Option(False, "--wait", help="Follow the cluster job to its end (slurm).")),
)
#: ExecutorOptions fields -> SlurmResources fields.
_RESOURCE_FIELDS = {
    "partition": "partition",
    "gpus": "gpus_per_node",
    "nodes": "nodes",
    "cpus_per_task": "cpus_per_task",
    "mem": "mem",
    "time": "time",
    "account": "account",
    "qos": "qos",
    "sbatch": "extra_sbatch",
    "requeue": "requeue",
}
_OPTION_NAMES = {name: option.param_decls[0] for name, _, option in EXECUTOR_PARAMETERS}


@dataclass(frozen=True)
class ExecutorOptions:
    """Where a training command runs, and a cluster job's resources (None: the config file's default)."""

    executor: ExecutorName
    executor_config: Path | None
    partition: str | None
    gpus: int | None
    nodes: int | None
    cpus_per_task: int | None
    mem: str | None
    time: str | None
    account: str | None
    qos: str | None
    sbatch: list[str] | None
    requeue: bool | None
    wait: bool

    def resources(self) -> dict[str, Any]:
        """The resources given on the command line, as :class:`SlurmResources` fields."""
        given = asdict(self)
        return {field: given[name] for name, field in _RESOURCE_FIELDS.items() if given[name] is not None}

    def refuse_cluster_options(self) -> None:
        """A usage error when a cluster option was given to a local run."""
        given = [_OPTION_NAMES[name] for name in _RESOURCE_FIELDS if getattr(self, name) is not None]
        given += ["--wait"] if self.wait else []
        if given:
            raise fail(f"{', '.join(given)} apply to a cluster job: add --executor slurm")


def submit_job(kind: Any, cfg: Any, *, out: Path, job: JobOptions, where: ExecutorOptions) -> int:
    """Submit the resolved job to the cluster (see the module docstring); returns the exit code."""
    from pydantic import ValidationError

    from training.rundir import RunDir
    from unit_collect.app.jobs.configs import config_paths
    from unit_collect.app.jobs.executor import ExecutorError, Launch
    from unit_collect.app.jobs.settings import load_settings, make_executor

    resources = where.resources()
    if job.nproc_per_node is not None:
        resources.setdefault("processes_per_node", job.nproc_per_node)
    run = RunDir(out.absolute())
    resumes = job.resumes(out)
    try:
        executor = make_executor(where.executor.value, load_settings(where.executor_config))
        resources = executor.validate_resources(resources)
        executor.check_paths({"--out": run.path, **config_paths(cfg)})
    except ValidationError as exc:
        reasons = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or 'resources'}: {e['msg']}" for e in exc.errors()
        )
        raise fail(f"invalid resources: {reasons.replace('Value error, ', '')}") from None
    except ExecutorError as exc:
        raise fail(str(exc)) from None
    if run.has_checkpoint() and not resumes:
        raise fail(f"{out} already holds a run; pass --resume to continue it or pick another --out")
    run.path.mkdir(parents=True, exist_ok=True)
    run.job_config_path.write_text(cfg.model_dump_json(indent=2))
    args = ["train", kind.name, str(cfg.data.dataset), "--out", str(run.path)]
    args += ["--config", str(run.job_config_path), *(["--auto-resume"] if resumes else [])]
    launch = Launch(
        job_id=run.path.name,
        name=run.path.name,
        argv=[*executor.train_command(), *args],
        display="unit-collect " + shlex.join(args),
        run_dir=run.path,
        resources=resources,
    )
    try:
        started = executor.start(launch, None)
    except ExecutorError as exc:
        raise fail(str(exc)) from None
    typer.echo(f"submitted {kind.name} as {executor.name} job {started.external_id}; log: {run.job_log_path}")
    return follow(executor, launch, started.external_id) if where.wait else EXIT_DONE


def follow(executor: Any, launch: Any, external_id: str | None) -> int:
    """Print the job's log as it grows until the job ends; its exit code (0 done, 1 failed, 3 stopped)."""
    from training.rundir import RunDir
    from unit_collect.app.jobs.records import JobRecord, JobState

    record = JobRecord(
        id=launch.job_id,
        kind="-",
        name=launch.name,
        dataset="-",
        state=JobState.QUEUED,
        run_dir=str(launch.run_dir),
        created_at=time.time(),
        executor=executor.name,
        external_id=external_id,
    )
    run, offset = RunDir(launch.run_dir), 0
    while True:
        text, offset = run.read_log_from(offset)
        sys.stdout.write(text)
        seen = executor.observe([record]).get(record.id)
        if seen is not None and seen.phase == "ended":
            sys.stdout.write(run.read_log_from(offset)[0])
            typer.echo(
                f"{executor.name} job {external_id}: {seen.state.value}"
                + (f": {seen.error}" if seen.error else "")
            )
            if seen.state == JobState.SUCCEEDED:
                return EXIT_DONE
            return EXIT_FAILED if seen.state == JobState.FAILED else EXIT_CANCELLED
        if seen is not None and seen.phase == "running":
            record = record.model_copy(update={"state": JobState.RUNNING})
        time.sleep(0.5)


def register_bench(bench: typer.Typer) -> None:
    """Add `bench jobs` to the bench group."""

    @bench.command("jobs")
    def bench_jobs(
        executors: list[ExecutorName] = typer.Option(
            [ExecutorName.local], "--executor", help="Executors to measure (repeatable): local, slurm."
        ),
        executor_config: Path | None = typer.Option(None, "--executor-config", help=CONFIG_HELP),
        repeats: int = typer.Option(3, min=1, max=20, help="Launches per executor (the median is reported)."),
        folder: Path | None = typer.Option(
            None, "--dir", help="Where the bench's dataset and runs go (default: a temporary folder)."
        ),
        out: Path | None = typer.Option(None, "--json-out", help="Also write the figures as JSON here."),
    ) -> None:
        """Per executor: seconds from submit to the job's first training step and from cancel to its end,
        against the same tiny pretraining started directly (the baseline, in the same run)."""
        from unit_collect.app.jobs.bench import bench_jobs as run_bench
        from unit_collect.app.jobs.executor import ExecutorError

        try:
            result = run_bench(
                [e.value for e in executors], config=executor_config, repeats=repeats, folder=folder
            )
        except ExecutorError as exc:
            raise fail(str(exc)) from None
        typer.echo(result.report())
        if out is not None:
            out.write_text(result.model_dump_json(indent=2))
