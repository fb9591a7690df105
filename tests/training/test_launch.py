"""The launcher of training processes (training.launch): exit codes, torchrun's command line and its
rendezvous (standalone, or from a SLURM step's environment), and --auto-resume."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from training_helpers import train_tiny

from training.launch import (
    EXIT_CANCELLED,
    EXIT_DONE,
    EXIT_FAILED,
    LaunchError,
    Rendezvous,
    exit_code_of_run,
    strip_option,
    torchrun_command,
)
from training.rundir import Progress, RunDir


def test_strip_option_removes_both_spellings() -> None:
    argv = ["train", "pretrain", "ds", "--nproc-per-node", "2", "--out", "r", "--nproc-per-node=4", "--x"]
    assert strip_option(argv, "--nproc-per-node") == ["train", "pretrain", "ds", "--out", "r", "--x"]


def test_torchrun_is_standalone_outside_a_slurm_step() -> None:
    env = {"SLURM_JOB_ID": "7", "SLURM_NNODES": "1"}  # a batch shell or salloc: no step
    assert Rendezvous.from_slurm(env) is None
    cmd = torchrun_command(2, ["python", "-m", "x"], None)
    assert cmd[1:4] == ["-m", "torch.distributed.run", "--standalone"]
    assert cmd[-5:] == ["--nproc-per-node=2", "--no-python", "python", "-m", "x"]


def test_rendezvous_from_a_slurm_step() -> None:
    env = {
        "SLURM_JOB_ID": "4242",
        "SLURM_STEP_ID": "0",
        "SLURM_NNODES": "3",
        "SLURM_NTASKS": "3",
        "SLURM_NODEID": "2",
        "MASTER_ADDR": "node07",
        "MASTER_PORT": "31337",
    }
    rdzv = Rendezvous.from_slurm(env)
    assert rdzv == Rendezvous(3, 2, "node07:31337", "4242")
    assert rdzv.args() == [
        "--nnodes=3",
        "--node-rank=2",
        "--rdzv-backend=c10d",
        "--rdzv-endpoint=node07:31337",
        "--rdzv-id=4242",
    ]
    # Without MASTER_ADDR/PORT (a user's own srun): the first node and a port from the job id.
    bare = {k: v for k, v in env.items() if not k.startswith("MASTER")}
    bare["SLURM_JOB_NODELIST"] = "127.0.0.1"
    assert Rendezvous.from_slurm(bare).endpoint == "127.0.0.1:" + str(29500 + 4242 % 20000)
    with pytest.raises(LaunchError, match="one task per node"):
        Rendezvous.from_slurm({**env, "SLURM_NTASKS": "6"})


def test_exit_code_of_a_torchrun_job_comes_from_rank_0s_progress(tmp_path: Path) -> None:
    run = RunDir(tmp_path)
    since = time.time() - 1
    assert exit_code_of_run(0, tmp_path, since=since, signalled=False) == EXIT_DONE
    assert exit_code_of_run(1, tmp_path, since=since, signalled=False) == EXIT_FAILED  # no progress at all
    run.write_progress(Progress(state="cancelled"))
    assert exit_code_of_run(1, tmp_path, since=since, signalled=False) == EXIT_CANCELLED
    # A "cancelled" left by an earlier launch says nothing about this one.
    assert exit_code_of_run(1, tmp_path, since=time.time() + 60, signalled=False) == EXIT_FAILED
    run.write_progress(Progress(state="failed", last_error="boom"))
    assert exit_code_of_run(1, tmp_path, since=since, signalled=False) == EXIT_FAILED
    assert exit_code_of_run(1, tmp_path, since=since, signalled=True) == EXIT_CANCELLED


def test_auto_resume_starts_a_run_that_never_saved_a_checkpoint(pose_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text("{}")  # a run stopped during its setup: config, no checkpoint
    assert train_tiny("pretrain", pose_store, out, "--steps", "2", "--resume").exit_code == 2
    r = train_tiny("pretrain", pose_store, out, "--steps", "2", "--auto-resume")
    assert r.exit_code == 0, r.output
    assert RunDir(out).read_progress().state == "done" and RunDir(out).can_resume()
    # With a checkpoint, --auto-resume continues it (and keeps the steps done).
    r = train_tiny("pretrain", pose_store, out, "--steps", "3", "--auto-resume")
    assert r.exit_code == 0, r.output
    assert RunDir(out).read_summary()["steps"] == 3
