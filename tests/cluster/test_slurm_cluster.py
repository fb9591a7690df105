"""The single-node SLURM test cluster works, and what a SLURM executor can observe on it.

Real daemons (slurmctld, slurmd, munged), real client commands. Every wait polls with backoff and a
generous limit (the machine has 2 busy cores); the timings printed (``TIMING ...``, shown with ``-s``)
are observations for /work/team/slurm.md, never asserted tightly.
"""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from slurm_cluster import (
    FINAL_STATES,
    SlurmCluster,
    free_port,
    parse_scontrol_line,
    unavailable_reason,
    wait_until,
)

# A Python process that logs the signals it gets (CONT, TERM, USR1, INT) with a time stamp, then on
# SIGTERM waits GRACE seconds and exits 3 (what `unit-collect train` does after its checkpoint).
SIGNAL_LOGGER = r"""
import os, signal, sys, time
log = open(sys.argv[1], "a", buffering=1)
def handler(sig, frame):
    log.write(f"{time.time():.3f} got {signal.Signals(sig).name.removeprefix('SIG')}\n")
    if sig == signal.SIGTERM:
        time.sleep(float(os.environ.get("GRACE", "0")))
        log.write(f"{time.time():.3f} exit 3\n")
        sys.exit(3)
for s in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT, signal.SIGCONT):
    signal.signal(s, handler)
log.write(f"{time.time():.3f} start job={os.environ['SLURM_JOB_ID']} "
          f"restart={os.environ.get('SLURM_RESTART_COUNT', 'none')}\n")
while True:
    time.sleep(0.1)
"""

# Two ranks of torch.distributed (gloo, CPU) that all_reduce their rank + 1 and write the sum.
ALL_REDUCE = r"""
import os, sys
import torch
import torch.distributed as dist
rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
dist.init_process_group("gloo", rank=rank, world_size=world)
t = torch.tensor([float(rank + 1)])
dist.all_reduce(t)
with open(os.path.join(sys.argv[1], f"rank{rank}.txt"), "w") as f:
    f.write(f"{rank} {world} {t.item():g} {os.environ.get('SLURM_JOB_ID')}\n")
dist.destroy_process_group()
"""


def timing(what: str, seconds: float) -> None:
    print(f"TIMING {what}: {seconds:.2f} s", flush=True)


def log_lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def events(path: Path) -> dict[str, float]:
    """First time stamp of each event of the signal logger's file (``start``, ``got TERM``, ...)."""
    out: dict[str, float] = {}
    for line in log_lines(path):
        stamp, _, rest = line.partition(" ")
        key = rest if rest.startswith("got ") or rest.startswith("exit") else rest.split()[0]
        out.setdefault(key, float(stamp))
    return out


def signal_job(
    cluster: SlurmCluster, tmp_path: Path, *sbatch_args: str, grace: float = 0.0
) -> tuple[int, Path]:
    """Submit the signal logger as the batch step (``exec``, so it is the step's process)."""
    script = tmp_path / "logger.py"
    script.write_text(SIGNAL_LOGGER)
    log = tmp_path / f"signals-{time.monotonic_ns()}.log"
    job = cluster.sbatch(
        *sbatch_args,
        "-o",
        str(tmp_path / "slurm-%j.out"),
        "--wrap",
        f"GRACE={grace} exec {sys.executable} {script} {log}",
    )
    return job, log


# ---------------------------------------------------------------------------------------------------
def test_cluster_is_private_and_clients_honour_its_munge_socket(slurm_cluster: SlurmCluster, tmp_path: Path):
    cfg = slurm_cluster.run("scontrol", "show", "config").stdout
    assert f"SLURM_CONF              = {slurm_cluster.conf_path}" in cfg
    assert f"AuthInfo                = socket={slurm_cluster.munge_socket}" in cfg
    assert f"SlurmctldPort           = {slurm_cluster.ctld_port}" in cfg
    assert str(slurm_cluster.root) in slurm_cluster.conf["StateSaveLocation"]
    assert slurm_cluster.munge_socket.is_socket()
    assert (
        not Path("/etc/slurm/slurm.conf").exists()
        or "unittest" not in Path("/etc/slurm/slurm.conf").read_text()
    )
    node = slurm_cluster.node_info()
    assert node["NodeAddr"] == "127.0.0.1" and node["State"] == "IDLE"
    assert int(node["CPUTot"]) == slurm_cluster.cpus

    # The same conf pointing at another munge socket: the client commands fail, so they really talk
    # to munged through AuthInfo=socket=..., not through the system's /run/munge socket.
    bad = tmp_path / "slurm.conf"
    bad.write_text(
        slurm_cluster.conf_path.read_text().replace(
            str(slurm_cluster.munge_socket), str(tmp_path / "no.socket")
        )
    )
    p = slurm_cluster.run("sinfo", check=False, timeout=60, env={**slurm_cluster.env, "SLURM_CONF": str(bad)})
    assert p.returncode != 0
    assert "munge" in (p.stderr + p.stdout).lower()


def test_sbatch_wrap_runs_and_writes_its_output(slurm_cluster: SlurmCluster, tmp_path: Path):
    t0 = time.monotonic()
    job = slurm_cluster.sbatch(
        "-J",
        "hello",
        "-o",
        str(tmp_path / "out-%j.txt"),
        "-e",
        str(tmp_path / "err-%j.txt"),
        "--wrap",
        "echo hello $SLURM_JOB_ID $SLURM_JOB_NAME ${SLURM_NTASKS:-unset}; echo oops >&2",
    )
    t_submit = time.monotonic() - t0
    info = slurm_cluster.wait_for(job, FINAL_STATES, timeout=120)
    timing("sbatch --wrap echo: submit -> COMPLETED seen", time.monotonic() - t0)
    timing("sbatch call itself", t_submit)
    assert info["JobState"] == "COMPLETED", info
    assert info["ExitCode"] == "0:0"
    assert info["StdOut"] == str(tmp_path / f"out-{job}.txt")
    assert (tmp_path / f"out-{job}.txt").read_text() == f"hello {job} hello unset\n"  # no -n: no SLURM_NTASKS
    assert (tmp_path / f"err-{job}.txt").read_text() == "oops\n"
    # A finished job: squeue lists it only when asked for all states; scontrol keeps it (MinJobAge).
    assert slurm_cluster.run("squeue", "-h", "-j", str(job), "-o", "%T").stdout.strip() == ""
    assert slurm_cluster.squeue_state(job) == "COMPLETED"


def test_pending_running_completed_failed_in_squeue_and_scontrol(slurm_cluster: SlurmCluster, tmp_path: Path):
    gate = tmp_path / "gate"
    wait_gate = f"while [ ! -e {gate} ]; do sleep 0.2; done"
    big = slurm_cluster.sbatch(
        "-n", str(slurm_cluster.cpus), "-o", str(tmp_path / "big.out"), "--wrap", f"{wait_gate}; echo done"
    )
    slurm_cluster.wait_for(big, "RUNNING")
    small = slurm_cluster.sbatch("-o", str(tmp_path / "small.out"), "--wrap", "echo failing; exit 7")
    pending = slurm_cluster.wait_for(small, "PENDING")
    # Waits for the CPUs the big job holds (Resources), or behind it (Priority) on some versions.
    assert pending["Reason"] in ("Resources", "Priority", "None"), pending
    assert slurm_cluster.squeue_state(small) == "PENDING"
    assert slurm_cluster.squeue_state(big) == "RUNNING"
    row = slurm_cluster.run("squeue", "-h", "-j", str(small), "-o", "%i|%T|%t|%r").stdout.strip()
    assert row.split("|")[:3] == [str(small), "PENDING", "PD"], row

    gate.touch()
    assert slurm_cluster.wait_for(big, FINAL_STATES)["JobState"] == "COMPLETED"
    failed = slurm_cluster.wait_for(small, FINAL_STATES)
    assert failed["JobState"] == "FAILED", failed
    assert failed["ExitCode"] == "7:0" and failed["Reason"] == "NonZeroExitCode"
    assert slurm_cluster.squeue_state(small) == "FAILED"
    assert (tmp_path / "small.out").read_text() == "failing\n"


def test_scancel_sends_term_then_kill_after_killwait(slurm_cluster: SlurmCluster, tmp_path: Path):
    # GRACE longer than KillWait: the process handles SIGTERM but does not exit, so slurmstepd SIGKILLs it.
    job, log = signal_job(slurm_cluster, tmp_path, grace=60)
    slurm_cluster.wait_for(job, "RUNNING")
    wait_until("logger start", lambda: "start" in events(log), 120)
    t0 = time.time()
    slurm_cluster.run("scancel", str(job))
    info = slurm_cluster.wait_for(job, "CANCELLED", timeout=120)
    timing(f"scancel -> CANCELLED (TERM ignored, KillWait={slurm_cluster.kill_wait})", time.time() - t0)
    assert slurm_cluster.run("squeue", "-h", "-j", str(job)).stdout.strip() == ""  # gone from squeue
    ev = events(log)
    assert "got TERM" in ev, log_lines(log)
    assert "exit 3" not in ev  # killed (SIGKILL) while still in its grace period
    assert time.time() - ev["got TERM"] >= slurm_cluster.kill_wait - 1  # not before KillWait
    assert info["ExitCode"] == "0:9", info  # signal 9
    timing("scancel -> SIGTERM delivered", ev["got TERM"] - t0)
    if "got CONT" in ev:
        assert ev["got CONT"] <= ev["got TERM"] + 0.5  # SIGCONT comes with it (a stopped job can handle TERM)


def test_scancel_graceful_exit_and_signal_only(slurm_cluster: SlurmCluster, tmp_path: Path):
    # Plain scancel; the process exits 3 quickly on SIGTERM: the job is still CANCELLED.
    job, log = signal_job(slurm_cluster, tmp_path, grace=0.2)
    slurm_cluster.wait_for(job, "RUNNING")
    wait_until("logger start", lambda: "start" in events(log), 120)
    slurm_cluster.run("scancel", str(job))
    info = slurm_cluster.wait_for(job, "CANCELLED")
    assert "exit 3" in events(log), log_lines(log)
    assert info["ExitCode"] == "3:0", info  # the process's own exit code (it was the batch step: exec)

    # scancel --signal=TERM without --batch: only job *steps* are signalled; a batch-only job gets nothing.
    job2, log2 = signal_job(slurm_cluster, tmp_path, grace=0.2)
    slurm_cluster.wait_for(job2, "RUNNING")
    wait_until("logger start", lambda: "start" in events(log2), 120)
    slurm_cluster.run("scancel", "--signal=TERM", str(job2))
    time.sleep(3)
    assert "got TERM" not in events(log2)
    assert slurm_cluster.state(job2) == "RUNNING"
    # --batch signals the batch step: the process exits 3 on its own and the job is FAILED 3:0
    # (not CANCELLED: the executor has to read exit code 3 as "stopped, resumable").
    slurm_cluster.run("scancel", "--batch", "--signal=TERM", str(job2))
    info2 = slurm_cluster.wait_for(job2, FINAL_STATES)
    assert "exit 3" in events(log2)
    assert (info2["JobState"], info2["ExitCode"], info2["Reason"]) == ("FAILED", "3:0", "NonZeroExitCode"), (
        info2
    )


@pytest.mark.slow
def test_time_limit_signal_ahead_then_timeout(slurm_cluster: SlurmCluster, tmp_path: Path):
    # The smallest limit is one minute (sbatch --time is in minutes; 0:01 rounds up); slurmctld checks
    # limits about every 30 s, so the kill comes 60-90 s after the start. --signal=B:USR1@45 asks for
    # USR1 to the batch step 45 s before the limit (same 30 s resolution).
    job, log = signal_job(slurm_cluster, tmp_path, "--time=0:01", "--signal=B:USR1@45", grace=60)
    running = slurm_cluster.wait_for(job, "RUNNING")
    assert running["TimeLimit"] == "00:01:00", running
    wait_until("logger start", lambda: "start" in events(log), 120)
    info = slurm_cluster.wait_for(job, "TIMEOUT", timeout=240)
    ev = events(log)
    start = ev["start"]
    assert "got USR1" in ev and "got TERM" in ev, log_lines(log)
    assert ev["got USR1"] < ev["got TERM"]
    assert ev["got TERM"] - start >= 55  # never before the limit (a little slack for clock rounding)
    assert info["Reason"] == "TimeLimit" and info["ExitCode"] == "0:9", info  # SIGKILL after KillWait
    assert "DUE TO TIME LIMIT" in (tmp_path / f"slurm-{job}.out").read_text()
    timing("time limit 1 min: start -> USR1 (asked @45 s before)", ev["got USR1"] - start)
    timing("time limit 1 min: start -> SIGTERM", ev["got TERM"] - start)
    timing("time limit 1 min: SIGTERM -> TIMEOUT seen", time.time() - ev["got TERM"])


def test_requeue_restarts_same_job_id_with_restart_count(slurm_cluster: SlurmCluster, tmp_path: Path):
    # --open-mode=append: a requeued job truncates its output file otherwise (the first run's log is lost).
    job, log = signal_job(slurm_cluster, tmp_path, "--open-mode=append", grace=0)
    slurm_cluster.wait_for(job, "RUNNING")
    wait_until("logger start", lambda: "start" in events(log), 120)
    t0 = time.monotonic()
    slurm_cluster.run("scontrol", "requeue", str(job))
    held = slurm_cluster.wait_for(job, "PENDING")
    timing("scontrol requeue -> PENDING", time.monotonic() - t0)
    assert held["Restarts"] == "1", held
    # A requeued job becomes eligible only ~2 minutes later (Reason=BeginTime); StartTime=now skips that.
    assert held["Reason"] in ("BeginTime", "None"), held
    slurm_cluster.run("scontrol", "update", f"JobId={job}", "StartTime=now")
    slurm_cluster.wait_for(job, "RUNNING", timeout=120)
    wait_until("second start", lambda: len([x for x in log_lines(log) if " start " in x]) == 2, 120)
    timing("scontrol requeue -> running again (with StartTime=now)", time.monotonic() - t0)
    starts = [x.split(" ", 1)[1] for x in log_lines(log) if " start " in x]
    assert starts == [f"start job={job} restart=none", f"start job={job} restart=1"], log_lines(log)
    assert "got TERM" in events(log)  # the first run was stopped with SIGTERM
    out = (tmp_path / f"slurm-{job}.out").read_text()
    assert "DUE TO JOB REQUEUE" in out  # kept by --open-mode=append

    # A job submitted with --no-requeue cannot be requeued.
    job2, _ = signal_job(slurm_cluster, tmp_path, "--no-requeue", grace=0)
    slurm_cluster.wait_for(job2, "RUNNING")
    p = slurm_cluster.run("scontrol", "requeue", str(job2), check=False)
    assert p.returncode != 0, p
    assert slurm_cluster.state(job2) == "RUNNING"
    print("REQUEUE --no-requeue refusal:", p.stderr.strip())


def test_preemption_cancels_or_requeues_by_partition(slurm_cluster: SlurmCluster, tmp_path: Path):
    sleeper = "trap 'echo TERM' TERM; while true; do sleep 0.2; done"
    scav = slurm_cluster.sbatch("-p", "scavenger", "-o", str(tmp_path / "scav.out"), "--wrap", sleeper)
    low = slurm_cluster.sbatch(
        "-p",
        "debug",
        "--open-mode=append",
        "-o",
        str(tmp_path / "low.out"),
        "--wrap",
        f"echo start; {sleeper}",
    )
    slurm_cluster.wait_for(scav, "RUNNING")
    slurm_cluster.wait_for(low, "RUNNING")
    t0 = time.monotonic()
    urgent = slurm_cluster.sbatch(
        "-p",
        "urgent",
        "-n",
        str(slurm_cluster.cpus),
        "-o",
        str(tmp_path / "urgent.out"),
        "--wrap",
        "echo urgent",
    )
    assert slurm_cluster.wait_for(scav, FINAL_STATES)["JobState"] == "PREEMPTED"
    timing("higher-tier submit -> victim PREEMPTED", time.monotonic() - t0)
    requeued = slurm_cluster.wait_for(low, "PENDING")
    assert requeued["Restarts"] == "1", requeued
    assert slurm_cluster.wait_for(urgent, FINAL_STATES)["JobState"] == "COMPLETED"
    assert "DUE TO PREEMPTION" in (tmp_path / "scav.out").read_text()
    assert "DUE TO PREEMPTION" in (tmp_path / "low.out").read_text()


def test_node_failure(slurm_cluster: SlurmCluster, tmp_path: Path):
    fragile = slurm_cluster.sbatch("--no-requeue", "-o", str(tmp_path / "f.out"), "--wrap", "sleep 600")
    sturdy = slurm_cluster.sbatch("--requeue", "-o", str(tmp_path / "s.out"), "--wrap", "sleep 600")
    slurm_cluster.wait_for(fragile, "RUNNING")
    slurm_cluster.wait_for(sturdy, "RUNNING")
    slurm_cluster.run("scontrol", "update", f"NodeName={slurm_cluster.node}", "State=DOWN", "Reason=test")
    failed = slurm_cluster.wait_for(fragile, FINAL_STATES)
    assert (failed["JobState"], failed["Reason"]) == ("NODE_FAIL", "NodeDown"), failed
    again = slurm_cluster.wait_for(sturdy, "PENDING")
    assert again["Restarts"] == "1", again  # a requeue-able job is requeued instead
    # (the fixture resumes the node afterwards)


def test_memory_over_limit_is_killed(slurm_cluster: SlurmCluster, tmp_path: Path):
    hog = (
        "import time; a = bytearray(300 * 2**20); a[::4096] = b'x' * len(a[::4096]); "
        "time.sleep(20); print('survived')"
    )
    job = slurm_cluster.sbatch(
        "--mem=50M", "-o", str(tmp_path / "m.out"), "--wrap", f'{sys.executable} -c "{hog}"'
    )
    info = slurm_cluster.wait_for(job, FINAL_STATES, timeout=120)
    out = (tmp_path / "m.out").read_text()
    assert "survived" not in out
    assert "Exceeded job memory limit" in out, out
    # No cgroups here (task/none): jobacct_gather's OverMemoryKill kills the step and the job is FAILED;
    # OUT_OF_MEMORY is what task/cgroup clusters show.
    assert info["JobState"] in ("FAILED", "OUT_OF_MEMORY"), info
    print("MEMORY state:", info["JobState"], info["Reason"], info["ExitCode"])
    # More memory than the node has: refused at submission.
    p = slurm_cluster.run("sbatch", f"--mem={slurm_cluster.memory_mb * 2}M", "--wrap", "true", check=False)
    assert p.returncode != 0, p.stdout
    assert "memory" in p.stderr.lower() or "configuration" in p.stderr.lower(), p.stderr
    print("MEMORY too much:", p.stderr.strip())


def test_srun_two_tasks_inside_sbatch(slurm_cluster: SlurmCluster, tmp_path: Path):
    script = tmp_path / "two.sh"
    script.write_text(
        "#!/bin/bash\n#SBATCH -n 2\n"
        "srun -n 2 -l bash -c 'echo task=$SLURM_PROCID of=$SLURM_NTASKS local=$SLURM_LOCALID "
        "node=$SLURMD_NODENAME step=$SLURM_STEP_ID'\n"
    )
    job = slurm_cluster.sbatch("-o", str(tmp_path / "two.out"), str(script))
    assert slurm_cluster.wait_for(job, FINAL_STATES)["JobState"] == "COMPLETED"
    lines = sorted(x.split(": ", 1)[1] for x in log_lines(tmp_path / "two.out"))
    node = slurm_cluster.node
    assert lines == [
        f"task=0 of=2 local=0 node={node} step=0",
        f"task=1 of=2 local=1 node={node} step=0",
    ], lines
    steps = slurm_cluster.run("scontrol", "show", "job", "-o", str(job)).stdout
    assert "NumTasks=2" in steps


@pytest.mark.slow
def test_torch_gloo_all_reduce_with_srun_env_rendezvous(slurm_cluster: SlurmCluster, tmp_path: Path):
    (tmp_path / "allreduce.py").write_text(ALL_REDUCE)
    port = free_port()
    script = tmp_path / "ddp.sh"
    script.write_text(
        "#!/bin/bash\n#SBATCH -n 2\n"
        'export MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)\n'
        f"export MASTER_PORT={port}\n"
        # one process per task; RANK/WORLD_SIZE/LOCAL_RANK from srun's SLURM_* of each task
        f"srun -n 2 bash -c 'RANK=$SLURM_PROCID WORLD_SIZE=$SLURM_NTASKS LOCAL_RANK=$SLURM_LOCALID "
        f"OMP_NUM_THREADS=1 exec {sys.executable} {tmp_path / 'allreduce.py'} {tmp_path}'\n"
    )
    t0 = time.monotonic()
    job = slurm_cluster.sbatch("-o", str(tmp_path / "ddp.out"), str(script))
    info = slurm_cluster.wait_for(job, FINAL_STATES, timeout=280)
    timing("srun -n 2 python gloo all_reduce: submit -> COMPLETED", time.monotonic() - t0)
    assert info["JobState"] == "COMPLETED", (info, (tmp_path / "ddp.out").read_text())
    for rank in (0, 1):
        assert (tmp_path / f"rank{rank}.txt").read_text() == f"{rank} 2 3 {job}\n"


@pytest.mark.slow
def test_torchrun_under_srun_one_launcher_per_node(slurm_cluster: SlurmCluster, tmp_path: Path):
    (tmp_path / "allreduce.py").write_text(ALL_REDUCE)
    port = free_port()
    script = tmp_path / "torchrun.sh"
    script.write_text(
        "#!/bin/bash\n#SBATCH --nodes=1 --ntasks-per-node=1 --cpus-per-task=2\n"
        'MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)\n'
        # the multi-node pattern: one torchrun per node, c10d rendezvous on the first node
        f"srun --ntasks-per-node=1 bash -c 'OMP_NUM_THREADS=1 exec {sys.executable} -m torch.distributed.run "
        "--nnodes=$SLURM_NNODES --node-rank=$SLURM_NODEID --nproc-per-node=2 --rdzv-backend=c10d "
        f"--rdzv-endpoint='$MASTER_ADDR':{port} --rdzv-id=$SLURM_JOB_ID "
        f"{tmp_path / 'allreduce.py'} {tmp_path}'\n"
    )
    t0 = time.monotonic()
    job = slurm_cluster.sbatch("-o", str(tmp_path / "torchrun.out"), str(script))
    info = slurm_cluster.wait_for(job, FINAL_STATES, timeout=280)
    timing("srun + torchrun --nproc-per-node 2 all_reduce: submit -> COMPLETED", time.monotonic() - t0)
    assert info["JobState"] == "COMPLETED", (info, (tmp_path / "torchrun.out").read_text())
    for rank in (0, 1):
        assert (tmp_path / f"rank{rank}.txt").read_text() == f"{rank} 2 3 {job}\n"


def test_dependency_chain(slurm_cluster: SlurmCluster, tmp_path: Path):
    gate = tmp_path / "gate"
    parent = slurm_cluster.sbatch(
        "-o", "/dev/null", "--wrap", f"while [ ! -e {gate} ]; do sleep 0.2; done; exit $(cat {gate})"
    )
    ok = slurm_cluster.sbatch(
        "--dependency", f"afterok:{parent}", "-o", str(tmp_path / "ok.out"), "--wrap", "echo ran"
    )
    anyway = slurm_cluster.sbatch(
        "--dependency", f"afterany:{parent}", "-o", str(tmp_path / "any.out"), "--wrap", "echo ran"
    )
    waiting = slurm_cluster.wait_for(ok, "PENDING")
    assert waiting["Reason"] == "Dependency" and waiting["Dependency"] == f"afterok:{parent}(unfulfilled)"
    gate.write_text("1")
    assert slurm_cluster.wait_for(parent, FINAL_STATES)["JobState"] == "FAILED"
    assert slurm_cluster.wait_for(anyway, FINAL_STATES)["JobState"] == "COMPLETED"
    # afterok on a failed parent never runs: it stays PENDING (the queue must cancel it itself).
    never = wait_until(
        "never", lambda: (j := slurm_cluster.job(ok)) and j["Reason"] == "DependencyNeverSatisfied" and j, 60
    )
    assert never["JobState"] == "PENDING" and never["Dependency"] == f"afterok:{parent}(failed)"
    assert not (tmp_path / "ok.out").exists()


def test_export_of_the_submitting_environment(slurm_cluster: SlurmCluster, tmp_path: Path):
    env = {**slurm_cluster.env, "UNIT_FOO": "bar"}
    show = "echo FOO=${UNIT_FOO:-unset} BAZ=${BAZ:-unset} CONF=${SLURM_CONF:-unset}; "
    show += "srun -n1 true && echo srun-ok"
    jobs = {
        name: slurm_cluster.sbatch(*args, "-o", str(tmp_path / f"{name}.out"), "--wrap", show, env=env)
        for name, args in {
            "default": (),
            "all_plus": ("--export=ALL,BAZ=2",),
            "none": ("--export=NONE",),
        }.items()
    }
    for job in jobs.values():
        slurm_cluster.wait_for(job, FINAL_STATES)
    out = {name: (tmp_path / f"{name}.out").read_text() for name in jobs}
    conf = slurm_cluster.conf_path
    assert out["default"].splitlines() == [f"FOO=bar BAZ=unset CONF={conf}", "srun-ok"]
    assert out["all_plus"].splitlines() == [f"FOO=bar BAZ=2 CONF={conf}", "srun-ok"]
    # --export=NONE: the variable is gone, and srun inside the job inherits SLURM_EXPORT_ENV=NONE, so
    # its steps start with an empty environment (no PATH): the step fails.
    assert out["none"].startswith("FOO=unset BAZ=unset CONF="), out["none"]
    assert "srun-ok" not in out["none"]


def test_sacct_needs_accounting(slurm_cluster: SlurmCluster):
    p = slurm_cluster.run("sacct", check=False)
    assert p.returncode != 0
    assert "accounting storage is disabled" in (p.stderr + p.stdout).lower()


def test_parse_scontrol_line_keeps_values_with_spaces():
    rec = parse_scontrol_line(
        "JobId=5 JobName=my job Reason=None Command=/a b/run.sh --x=1 WorkDir=/tmp/w d "
        "CPUs/Task=1 ReqB:S:C:T=0:0:*:*"
    )
    assert rec["JobName"] == "my job"
    assert rec["Command"] == "/a b/run.sh --x=1"
    assert rec["WorkDir"] == "/tmp/w d"
    assert rec["CPUs/Task"] == "1" and rec["ReqB:S:C:T"] == "0:0:*:*"


# -------------------------------------------- clusters of their own (not the session's shared one)
@pytest.mark.slow
def test_min_job_age_purges_finished_jobs(tmp_path: Path):
    _skip_unless_available()
    with SlurmCluster.start(extra_conf={"MinJobAge": "2"}) as cluster:
        job = cluster.sbatch("-o", str(tmp_path / "x.out"), "--wrap", "true")
        cluster.wait_for(job, FINAL_STATES)
        t_end = time.monotonic()
        wait_until("purge of the finished job", lambda: cluster.job(job) is None, 240)
        timing("MinJobAge=2: COMPLETED -> unknown to scontrol", time.monotonic() - t_end)
        p = cluster.run("scontrol", "show", "job", str(job), check=False)
        assert p.returncode != 0 and "Invalid job id" in p.stderr
        assert cluster.squeue_state(job) is None


def test_teardown_stops_everything_and_removes_the_folder(tmp_path: Path):
    _skip_unless_available()
    gate = tmp_path / "never"
    with SlurmCluster.start() as cluster:
        root = cluster.root
        pids = {name: p.pid for name, p in cluster._procs.items()}
        # A running job, and a process that escapes proctrack/linuxproc (double fork + setsid).
        cluster.sbatch("-o", "/dev/null", "--wrap", f"while [ ! -e {gate} ]; do sleep 0.2; done")
        job = cluster.sbatch("-o", "/dev/null", "--wrap", "setsid bash -c 'sleep 600 & disown' ; sleep 600")
        cluster.wait_for(job, "RUNNING")
        wait_until("job processes visible", lambda: len(_sleepers(cluster.stray_pids())) >= 2, 60)
    assert not root.exists()
    for name, pid in pids.items():
        assert not Path(f"/proc/{pid}").exists() or _is_zombie(pid), name
    assert list(_pids_naming(str(root))) == []
    for port in (cluster.ctld_port, cluster.slurmd_port):  # nobody listens on its ports any more
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", port)) != 0, port


def _sleepers(pids) -> list[int]:
    out = []
    for pid in pids:
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes() == b"sleep\x00600\x00":
                out.append(pid)
        except OSError:
            continue
    return out


def _skip_unless_available() -> None:
    reason = unavailable_reason()
    if reason:
        pytest.skip(reason)


def _is_zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z"
    except OSError:
        return True


def _pids_naming(marker: str):
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if marker.encode() in (d / "environ").read_bytes() + (d / "cmdline").read_bytes():
                    yield int(d.name)
            except OSError:
                continue


NON_ROOT_SMOKE = r"""
import subprocess, sys
sys.path.insert(0, sys.argv[1])
from slurm_cluster import SlurmCluster
with SlurmCluster.start() as c:
    print("ROOT", c.root, flush=True)
    job = c.sbatch("-n", "2", "-o", str(c.root / "jobs" / "id.out"), "--wrap", "id -un; srun -n 2 hostname")
    info = c.wait_for(job, ("COMPLETED", "FAILED", "CANCELLED"), timeout=120)
    print("STATE", info["JobState"], info["UserId"], flush=True)
    print("OUT", " ".join((c.root / "jobs" / "id.out").read_text().split()), flush=True)
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="starts the cluster as another user (needs root to switch)")
def test_cluster_as_a_non_root_user(tmp_path: Path):
    _skip_unless_available()
    setpriv = shutil.which("setpriv")
    try:
        nobody = pwd.getpwnam("nobody")
    except KeyError:
        pytest.skip("no user nobody")
    if setpriv is None:
        pytest.skip("setpriv (util-linux) not installed")
    argv = [setpriv, f"--reuid={nobody.pw_uid}", f"--regid={nobody.pw_gid}", "--clear-groups"]
    argv += [sys.executable, "-c", NON_ROOT_SMOKE, str(Path(__file__).parent)]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "PYTEST_"))}
    p = subprocess.run(
        argv, env={**env, "HOME": "/tmp"}, cwd="/tmp", capture_output=True, text=True, timeout=240
    )
    assert p.returncode == 0, p.stdout + p.stderr
    lines = dict(line.split(" ", 1) for line in p.stdout.splitlines() if " " in line)
    assert lines["STATE"] == f"COMPLETED {nobody.pw_name}({nobody.pw_uid})", p.stdout
    node = socket.gethostname().split(".")[0]
    assert lines["OUT"] == f"{nobody.pw_name} {node} {node}", p.stdout
    assert not Path(lines["ROOT"]).exists()
    assert list(_pids_naming(lines["ROOT"])) == []
