"""What the SLURM executor checks and writes before anything reaches a cluster (no cluster needed): the
resources' validation, the batch script, the executor config file, the shared-roots check of every path
(API and CLI), and how each end a cluster reports maps onto the queue's states."""

from __future__ import annotations

import shlex
import time
from pathlib import Path

import pytest
from executor_helpers import make_dataset, slurm_config, slurm_service
from pydantic import ValidationError
from typer.testing import CliRunner

from unit_collect.app.cli import app
from unit_collect.app.jobs.executor import ExecutorError, Launch, PathNotShared
from unit_collect.app.jobs.records import JobRecord, JobState
from unit_collect.app.jobs.resources import SlurmResources, time_limit_seconds
from unit_collect.app.jobs.settings import ExecutorSettings, load_settings, make_executor
from unit_collect.app.jobs.slurm import batch_script, ended
from unit_collect.app.jobs.slurm_client import Accounting, parse_scontrol


@pytest.mark.parametrize(
    ("text", "seconds"),
    [
        ("90", 5400),
        ("5:30", 330),
        ("4:00:00", 14400),
        ("1-12", 129600),
        ("2-1:30", 178200),
        ("1-0:0:5", 86405),
    ],
)
def test_time_limits_in_every_slurm_form(text: str, seconds: int) -> None:
    assert time_limit_seconds(text) == seconds


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"time": "4h"}, "not a SLURM time"),
        ({"time": "0"}, "longer than 0"),
        ({"time": "1", "signal_before_limit_s": 60}, "must be shorter than the time limit"),
        ({"partition": "gpu; rm -rf /"}, "String should match pattern"),
        ({"mem": "lots"}, "String should match pattern"),
        ({"extra_sbatch": ["--output=/tmp/x"]}, "--output is set by unit-collect itself"),
        ({"extra_sbatch": ["--constraint=a100\n#SBATCH --x"]}, "one sbatch option per line"),
        ({"extra_sbatch": ["hostname"]}, "one sbatch option per line"),
        ({"gpus_per_node": -1}, "greater than or equal to 0"),
        ({"nodes": 2, "typo": 1}, "Extra inputs are not permitted"),
    ],
)
def test_bad_resources_are_refused_saying_what(fields: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        SlurmResources.model_validate(fields)


def _launch(run: Path, argv: list[str] | None = None) -> Launch:
    return Launch(
        job_id="pretrain-1",
        name="my run",
        argv=argv
        or ["/venv/bin/python", "-m", "unit_collect.app.cli", "train", "pretrain", "/d s", "--out", str(run)],
        display="unit-collect train pretrain",
        run_dir=run,
    )


def test_the_batch_script_holds_the_resources_and_quotes_every_path(tmp_path: Path) -> None:
    run = tmp_path / "runs with space" / "pretrain-1"
    resources = SlurmResources(
        partition="gpu",
        gpus_per_node=4,
        nodes=2,
        cpus_per_task=16,
        mem="64G",
        time="4:00:00",
        account="lab",
        qos="normal",
        extra_sbatch=["#SBATCH --constraint=a100", "--exclusive"],
    )
    script = batch_script(_launch(run), resources, setup=["module load cuda"])
    lines = script.splitlines()
    assert lines[0] == "#!/bin/bash"
    for line in (
        f"#SBATCH --output={shlex.quote(str(run / 'job.log'))}",
        "#SBATCH --open-mode=append",
        "#SBATCH --nodes=2",
        "#SBATCH --ntasks-per-node=1",
        "#SBATCH --partition=gpu",
        "#SBATCH --cpus-per-task=16",
        "#SBATCH --mem=64G",
        "#SBATCH --time=4:00:00",
        "#SBATCH --account=lab",
        "#SBATCH --qos=normal",
        "#SBATCH --gpus-per-node=4",
        "#SBATCH --requeue",
        "#SBATCH --signal=B:USR1@120",
        "#SBATCH --constraint=a100",
        "#SBATCH --exclusive",
        "module load cuda",
    ):
        assert line in lines, line
    srun = next(line for line in lines if line.startswith("srun "))
    # One torchrun per node with 4 processes each; the dataset path with a space stays one argument.
    assert srun.endswith("--auto-resume --nproc-per-node 4 &") and "'/d s'" in srun
    assert "--cpus-per-task=16" in srun  # srun does not inherit it from the job (SLURM >= 22.05)
    assert any(line.startswith("MASTER_ADDR=$(scontrol show hostnames") for line in lines)
    # Every #SBATCH line comes before the first command (sbatch stops reading them there).
    first_command = next(i for i, line in enumerate(lines[1:], 1) if not line.startswith("#"))
    assert all(i < first_command for i, line in enumerate(lines) if line.startswith("#SBATCH"))
    single = batch_script(_launch(run), SlurmResources(requeue=False, signal_before_limit_s=0))
    assert (
        "#SBATCH --no-requeue" in single and "#SBATCH --signal" not in single and "MASTER_ADDR" not in single
    )


def test_the_executor_config_file_is_checked(tmp_path: Path) -> None:
    with pytest.raises(ExecutorError, match="needs a slurm: section with shared_roots"):
        make_executor("slurm", ExecutorSettings())  # no file: no slurm section
    bad = tmp_path / "bad.yaml"
    bad.write_text("slurm:\n  shared_roots: []\n  defaults: {time: 4h}\n")
    with pytest.raises(ExecutorError, match=r"bad.yaml: slurm.shared_roots: List should have at least 1"):
        load_settings(bad)
    with pytest.raises(ExecutorError, match="cannot read the executor config"):
        load_settings(tmp_path / "missing.yaml")
    elsewhere = tmp_path / "elsewhere.yaml"
    elsewhere.write_text(f"slurm:\n  shared_roots: [{tmp_path}]\n")
    with pytest.raises(PathNotShared, match=r"this Python environment .* is not on a filesystem"):
        make_executor("slurm", load_settings(elsewhere))  # the venv is in the checkout, not shared
    with pytest.raises(ExecutorError, match="unknown executor 'ray'"):
        make_executor("ray", ExecutorSettings())


def test_paths_the_cluster_cannot_see_are_refused_by_the_api(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from unit_collect.app.service.app import create_app
    from unit_collect.app.service.settings import ServiceSettings

    data_dir = tmp_path / "data"
    make_dataset(data_dir / "datasets" / "ds", ["ball", "nut"])
    shared = tmp_path / "shared"  # the cluster sees this folder and the checkout, not the data dir
    shared.mkdir()
    settings = slurm_service(data_dir, slurm_config(tmp_path, shared))
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
        r = client.post("/api/jobs", json={"kind": "pretrain", "dataset": "ds"})
        assert r.status_code == 422, r.text
        assert "is not on a filesystem that the SLURM compute nodes see" in r.json()["detail"]
        assert str(shared) in r.json()["detail"]
        assert client.get("/api/jobs").json() == []  # nothing queued, no run directory made
        assert not (data_dir / "runs").exists() or list((data_dir / "runs").iterdir()) == []
        bad = client.post(
            "/api/jobs", json={"kind": "pretrain", "dataset": "ds", "resources": {"time": "4h"}}
        )
        assert bad.status_code == 422 and bad.json()["errors"][0]["loc"].startswith("body.resources")
    local = ServiceSettings(data_dir=data_dir, sensor="none", mocap="none", viewer=False)
    with TestClient(create_app(local), base_url="http://127.0.0.1") as client:
        r = client.post("/api/jobs", json={"kind": "pretrain", "dataset": "ds", "resources": {"time": "1"}})
        assert r.status_code == 422 and "takes no resources" in r.json()["detail"]
        assert client.get("/api/jobs/executor").json() == {
            "name": "local",
            "resources_schema": None,
            "defaults": None,
            "shared_roots": [],
        }


def test_the_train_command_refuses_cluster_options_without_a_cluster(tmp_path: Path) -> None:
    runner = CliRunner()
    base = ["train", "pretrain", str(tmp_path), "--out", str(tmp_path / "r"), "--preset", "tiny"]
    r = runner.invoke(app, [*base, "--gpus", "2", "--time", "1:00:00"])
    assert r.exit_code == 2 and "--gpus, --time apply to a cluster job: add --executor slurm" in r.output
    shared = tmp_path / "shared"
    shared.mkdir()
    config = slurm_config(tmp_path, shared)
    r = runner.invoke(app, [*base, "--executor", "slurm", "--executor-config", str(config)])
    assert r.exit_code == 2 and "--out" in r.output and "is not on a filesystem" in r.output
    r = runner.invoke(app, [*base, "--executor", "slurm", "--executor-config", str(config), "--time", "4h"])
    assert r.exit_code == 2 and "invalid resources: time" in r.output and "not a SLURM time" in r.output
    assert not (tmp_path / "r").exists()  # refused before anything was written


def _job(tmp_path: Path) -> JobRecord:
    return JobRecord(
        id="j",
        kind="pretrain",
        name="j",
        dataset="-",
        state=JobState.RUNNING,
        run_dir=str(tmp_path),
        created_at=time.time(),
        executor="slurm",
        external_id="42",
    )


@pytest.mark.parametrize(
    ("state", "exit_record", "cancelled", "expected"),
    [
        ("COMPLETED", (0, "none"), False, JobState.SUCCEEDED),
        ("FAILED", (3, "none"), True, JobState.CANCELLED),  # the dashboard's own cancel
        ("CANCELLED", None, False, JobState.CANCELLED),  # someone's scancel
        ("TIMEOUT", (3, "term"), False, JobState.TIMEOUT),
        ("FAILED", (3, "time_limit"), False, JobState.TIMEOUT),  # stopped by the early signal
        ("FAILED", (143, "time_limit"), False, JobState.TIMEOUT),  # ... before its handlers were in
        ("DEADLINE", None, False, JobState.TIMEOUT),
        ("PREEMPTED", (3, "term"), False, JobState.PREEMPTED),
        ("NODE_FAIL", None, False, JobState.NODE_FAIL),
        ("BOOT_FAIL", None, False, JobState.NODE_FAIL),
        ("OUT_OF_MEMORY", None, False, JobState.FAILED),
        ("FAILED", (1, "none"), False, JobState.FAILED),
        (None, (0, "none"), False, JobState.SUCCEEDED),  # forgotten by slurmctld: the exit record tells
        (None, (3, "term"), False, JobState.CANCELLED),
        (None, None, False, JobState.FAILED),  # forgotten and no record: killed, said so
    ],
)
def test_every_end_of_a_slurm_job_maps_to_a_queue_state(
    tmp_path: Path, state: str | None, exit_record: tuple | None, cancelled: bool, expected: JobState
) -> None:
    record = None if state is None else Accounting(state, None, None, "")
    seen = ended(_job(tmp_path), record, exit_record, cancelled=cancelled)
    assert seen.phase == "ended" and seen.state == expected
    if expected in (JobState.TIMEOUT, JobState.PREEMPTED, JobState.NODE_FAIL):
        assert "resume continues from its last checkpoint" in seen.error
    if state is None and exit_record is None:
        assert "left no exit record" in seen.error
    if state == "OUT_OF_MEMORY":
        assert "out of memory" in seen.error


def test_a_memory_kill_without_cgroups_reads_as_out_of_memory(tmp_path: Path) -> None:
    (tmp_path / "job.log").write_text("slurmstepd-vm: error: Exceeded job memory limit\n")
    seen = ended(_job(tmp_path), Accounting("FAILED", 0, 9, "JobLaunchFailure"), None, cancelled=False)
    assert seen.state == JobState.FAILED and seen.error.startswith("out of memory")


def test_scontrol_records_keep_values_with_spaces() -> None:
    rec = parse_scontrol(
        "JobId=5 JobName=my job Reason=None Command=/a b/run.sh --x=1 CPUs/Task=1 ExitCode=3:0"
    )
    assert rec["JobName"] == "my job" and rec["Command"] == "/a b/run.sh --x=1" and rec["ExitCode"] == "3:0"
