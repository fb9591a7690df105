"""The SLURM executor on the real single-node test cluster: the dashboard's API and the job queue submit,
watch, cancel, resume and chain jobs there as they do locally; what the cluster does to a job (time limit,
preemption, node failure) shows as such and resumes from the checkpoint; two CPU processes train one run
through srun + torchrun (gloo); a restarted dashboard follows its jobs again.

Jobs of the real `unit-collect train` where the trainer itself matters (cancel and resume of a tiny
pretraining, its chained pose head, the time limit, DDP); the queue's stand-in trainer (same process
contract, no torch import) where the cluster's side is what is tested.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from executor_helpers import (
    ROOT,
    STAND_IN,
    make_dataset,
    point_at,
    slurm_config,
    slurm_queue,
    slurm_service,
    wait_until,
)
from fastapi.testclient import TestClient

from training.rundir import RunDir
from unit_collect.app.jobs import JobQueue, JobState, build_job_config

pytestmark = pytest.mark.slow


@pytest.fixture
def cluster(slurm_cluster, monkeypatch):
    point_at(slurm_cluster, monkeypatch)
    return slurm_cluster


def _stand_in_config(dataset: Path):
    return build_job_config("pretrain", dataset=dataset, overrides={"trainer": {"steps": 3}})


def _train_steps(run: Path) -> list[int]:
    return [m["step"] for m in RunDir(run).read_metrics() if m.get("kind") == "train"]


def test_dashboard_jobs_on_slurm_progress_cancel_resume_and_a_chained_pose_head(
    cluster, tmp_path: Path
) -> None:
    from unit_collect.app.service.app import create_app

    data_dir = tmp_path / "data"
    make_dataset(data_dir / "datasets" / "ds", ["ball", "nut", "ball", "nut", "ball", "nut"])
    settings = slurm_service(data_dir, slurm_config(tmp_path, tmp_path))
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
        info = client.get("/api/jobs/executor").json()
        assert info["name"] == "slurm" and "time" in info["resources_schema"]["properties"]
        assert info["defaults"]["time"] == "10"
        trainer = {"steps": 150, "log_every": 5, "checkpoint_every": 10}
        body = {"kind": "pretrain", "dataset": "ds", "preset": "tiny", "config": {"trainer": trainer}}
        created = client.post("/api/jobs", json={**body, "resources": {"time": "15"}})
        assert created.status_code == 201, created.text
        job = created.json()
        assert job["executor"] == "slurm" and job["resources"]["time"] == "15" and job["state"] == "queued"

        def get() -> dict:
            return client.get(f"/api/jobs/{job['id']}").json()

        # Progress and the log come through the run directory, as for a local job.
        running = wait_until(
            "step 20", lambda: (j := get())["progress"] and j["progress"]["step"] >= 20 and j
        )
        assert running["state"] == "running" and running["external_id"] and running["cluster_state"]
        assert 0 < running["progress"]["fraction"] < 1 and running["cancellable"]
        log = client.get(f"/api/jobs/{job['id']}/log").json()["text"]
        assert f"SLURM job {running['external_id']} on" in log
        assert client.post(f"/api/jobs/{job['id']}/cancel").status_code == 200
        cancelled = wait_until("cancelled", lambda: (j := get())["state"] == "cancelled" and j, 120)
        assert cancelled["returncode"] == 3 and cancelled["resumable"] and not cancelled["error"]
        run = RunDir(cancelled["run_dir"])
        stopped_at = run.read_progress().step
        assert run.read_progress().state == "cancelled" and run.can_resume() and stopped_at < 150

        assert client.post(f"/api/jobs/{job['id']}/resume").json()["state"] == "queued"
        wait_until("running again", lambda: get()["state"] == "running", 120)
        head = client.post(
            "/api/jobs",
            json={"kind": "pose", "dataset": "ds", "preset": "tiny", "representation": job["id"],
                  "config": {"trainer": {"epochs": 2}}},
        )  # fmt: skip
        assert head.status_code == 201, head.text
        assert head.json()["waiting_for"] == job["id"] and head.json()["external_id"] is None
        done = wait_until(
            "pretrain done", lambda: (j := get())["state"] in ("succeeded", "failed") and j, 300
        )
        assert done["state"] == "succeeded", done["error"]
        assert done["attempts"] == 2 and done["summary"]["steps"] == 150
        steps = _train_steps(run.path)
        assert steps == sorted(set(steps)) and steps[-1] == 150  # each step once, across the resume
        assert "--auto-resume" in client.get(f"/api/jobs/{job['id']}/log").json()["text"]

        head_id = head.json()["id"]
        pose = wait_until(
            "pose done",
            lambda: (
                (j := client.get(f"/api/jobs/{head_id}").json())["state"] in ("succeeded", "failed") and j
            ),
            300,
        )
        assert pose["state"] == "succeeded", pose["error"]
        assert pose["started_at"] >= done["finished_at"] and pose["executor"] == "slurm"
        assert pose["summary"]["constant_baseline"] is not None


def test_a_job_killed_at_its_time_limit_is_timeout_and_resumes_from_its_checkpoint(
    cluster, tmp_path: Path
) -> None:
    dataset = tmp_path / "ds"
    make_dataset(dataset, ["ball", "nut", "ball"])
    config = build_job_config(
        "pretrain",
        dataset=dataset,
        overrides={"trainer": {"steps": 5_000_000, "log_every": 10, "checkpoint_every": 20}},
    )
    queue = slurm_queue(tmp_path, slurm_config(tmp_path, tmp_path))
    try:
        job = queue.submit("pretrain", config, dataset=dataset, resources={"time": "1"})  # one minute
        ended = queue.wait(job.id, 300)
        assert ended.state == JobState.TIMEOUT, (ended.error, queue.read_log(job.id)[0][-2000:])
        assert "time limit" in ended.error and "resume" in ended.error
        run = RunDir(ended.run_dir)
        assert run.can_resume() and run.read_progress().state == "cancelled"  # checkpointed on SIGTERM
        assert "DUE TO TIME LIMIT" in queue.read_log(job.id)[0]
        saved = run.read_progress().step
        queue.resume(job.id)
        wait_until("steps after the resume", lambda: max(_train_steps(run.path), default=0) > saved + 10)
        steps = _train_steps(run.path)
        assert steps == sorted(set(steps))  # continued from the checkpoint: no step twice, none restarted
        queue.cancel(job.id)
        assert queue.wait(job.id, 120).state == JobState.CANCELLED
    finally:
        queue.close()


def test_two_cpu_processes_train_one_run_directory_through_srun_and_torchrun(cluster, tmp_path: Path) -> None:
    dataset = tmp_path / "ds"
    make_dataset(dataset, ["ball", "nut", "ball"])
    config = build_job_config(
        "pretrain", dataset=dataset, overrides={"trainer": {"steps": 6, "log_every": 1, "device": "cpu"}}
    )
    queue = slurm_queue(tmp_path, slurm_config(tmp_path, tmp_path))
    try:
        resources = {"processes_per_node": 2, "cpus_per_task": 2}
        job = queue.wait(queue.submit("pretrain", config, dataset=dataset, resources=resources).id, 400)
    finally:
        queue.close()
    log = RunDir(job.run_dir).read_log_from(0)[0]
    assert job.state == JobState.SUCCEEDED, (job.error, log[-3000:])
    assert "--rdzv-backend=c10d" in log and f"--rdzv-id={job.external_id}" in log
    assert log.count("(batch 4 x 2 processes)") == 2  # both ranks trained, in one group
    run = RunDir(job.run_dir)
    assert _train_steps(run.path) == [1, 2, 3, 4, 5, 6]  # rank 0 alone writes: each step once
    assert run.read_progress().state == "done" and run.read_summary()["steps"] == 6
    assert run.read_config()["trainer"]["steps"] == 6 and "never saved a checkpoint" not in log


def test_the_early_time_limit_signal_stops_the_step_for_a_checkpoint(
    cluster, tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.setenv("STAND_IN_STEPS", "400")
    monkeypatch.setenv("STAND_IN_STEP_S", "0.1")
    queue = slurm_queue(tmp_path, slurm_config(tmp_path, tmp_path), command=STAND_IN)
    try:
        job = queue.submit("pretrain", _stand_in_config(tmp_path), dataset=tmp_path)
        run = RunDir(job.run_dir)
        wait_until("a few steps", lambda: len(_train_steps(run.path)) >= 3)
        # What sbatch --signal=B:USR1@N sends N seconds before the limit, sent now.
        cluster.run("scancel", "--batch", "--signal=USR1", queue.get(job.id).external_id)
        ended = queue.wait(job.id, 120)
        assert ended.state == JobState.TIMEOUT and ended.returncode == 3, ended
        assert "time limit near, stopping for a checkpoint" in queue.read_log(job.id)[0]
        saved = run.read_progress().step
        monkeypatch.setenv("STAND_IN_STEPS", str(saved + 3))
        done = queue.wait(queue.resume(job.id).id, 120)
        assert done.state == JobState.SUCCEEDED, done.error
        assert f"from step {saved} (resume=True)" in queue.read_log(job.id)[0]
    finally:
        queue.close()


def test_preemption_ends_a_job_or_requeues_it_to_continue(cluster, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_STEPS", "300")
    monkeypatch.setenv("STAND_IN_STEP_S", "0.2")
    queue = slurm_queue(tmp_path, slurm_config(tmp_path, tmp_path), command=STAND_IN)
    try:
        dropped = queue.submit(
            "pretrain", _stand_in_config(tmp_path), dataset=tmp_path, resources={"partition": "scavenger"}
        )
        requeued = queue.submit("pretrain", _stand_in_config(tmp_path), dataset=tmp_path)  # debug: REQUEUE
        for job in (dropped, requeued):
            wait_until("a few steps", lambda job=job: len(_train_steps(Path(job.run_dir))) >= 3)
        urgent = cluster.sbatch(
            "-p", "urgent", "-n", str(cluster.cpus), "-o", "/dev/null", "--wrap", "sleep 2"
        )
        gone = queue.wait(dropped.id, 120)
        assert gone.state == JobState.PREEMPTED and "preempted" in gone.error, gone
        back = wait_until(
            "requeued", lambda: (j := queue.get(requeued.id)).state == JobState.QUEUED and j, 120
        )
        assert "requeued by the cluster" in back.cluster_state
        cluster.wait_for(urgent, "COMPLETED")
        saved = RunDir(requeued.run_dir).read_progress().step
        monkeypatch.setenv("STAND_IN_STEPS", str(saved + 3))  # the rerun's environment is exported again
        # A requeued job is held for two minutes (BeginTime); let it start now.
        cluster.run("scontrol", "update", f"JobId={back.external_id}", "StartTime=now")
        done = queue.wait(requeued.id, 180)
        assert done.state == JobState.SUCCEEDED and done.external_id == back.external_id, done
        assert f"from step {saved} (resume=True)" in queue.read_log(requeued.id)[0]  # --auto-resume
        assert queue.resume(gone.id).state == JobState.QUEUED  # the preempted one resumes by hand
    finally:
        queue.close()


def test_node_failure_without_requeue_is_node_fail(cluster, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_STEPS", "1000")
    queue = slurm_queue(tmp_path, slurm_config(tmp_path, tmp_path, requeue=False), command=STAND_IN)
    try:
        job = queue.submit("pretrain", _stand_in_config(tmp_path), dataset=tmp_path)
        wait_until("a few steps", lambda: len(_train_steps(Path(job.run_dir))) >= 3)
        assert "#SBATCH --no-requeue" in (Path(job.run_dir) / "slurm" / "launch-1.sbatch").read_text()
        cluster.run("scontrol", "update", f"NodeName={cluster.node}", "State=DOWN", "Reason=test")
        ended = queue.wait(job.id, 120)
        assert ended.state == JobState.NODE_FAIL and "node" in ended.error, ended
        assert queue.resume(job.id).state == JobState.QUEUED
    finally:
        queue.close()


def test_a_restarted_dashboard_follows_its_running_cluster_job(cluster, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_STEPS", "60")
    monkeypatch.setenv("STAND_IN_STEP_S", "0.1")
    config = slurm_config(tmp_path, tmp_path)
    queue = slurm_queue(tmp_path, config, command=STAND_IN)
    job = queue.submit("pretrain", _stand_in_config(tmp_path), dataset=tmp_path)
    wait_until("running", lambda: queue.get(job.id).state == JobState.RUNNING)
    slurm_id = queue.get(job.id).external_id
    queue.close()  # the server stops; the cluster job does not
    assert cluster.state(int(slurm_id)) == "RUNNING"
    again = slurm_queue(tmp_path, config, command=STAND_IN)
    try:
        assert again.get(job.id).state == JobState.RUNNING
        done = again.wait(job.id, 120)
        assert done.state == JobState.SUCCEEDED and done.attempts == 1, done
    finally:
        again.close()


def test_a_local_server_does_not_follow_a_cluster_job_and_says_so(
    cluster, tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.setenv("STAND_IN_STEPS", "1000")
    queue = slurm_queue(tmp_path, slurm_config(tmp_path, tmp_path), command=STAND_IN)
    job = queue.submit("pretrain", _stand_in_config(tmp_path), dataset=tmp_path)
    wait_until("running", lambda: queue.get(job.id).state == JobState.RUNNING)
    slurm_id = queue.get(job.id).external_id
    queue.close()
    local = JobQueue(tmp_path / "jobs.sqlite", tmp_path / "runs")  # started without --executor slurm
    try:
        seen = local.get(job.id)
        assert seen.state == JobState.INTERRUPTED
        assert f"launched on slurm (job {slurm_id})" in seen.error and "--executor slurm" in seen.error
        assert cluster.state(int(slurm_id)) == "RUNNING"  # not touched: it is the cluster's
    finally:
        local.close()


def test_train_command_submits_to_slurm_and_waits_for_the_job(cluster, tmp_path: Path) -> None:
    dataset = tmp_path / "ds"
    make_dataset(dataset, ["ball", "nut", "ball"])
    out = tmp_path / "run"
    exe = str(Path(sys.executable).with_name("unit-collect"))
    cmd = [exe, "train", "pretrain", str(dataset), "--out", str(out), "--preset", "tiny", "--steps", "3",
           "--executor", "slurm", "--executor-config", str(slurm_config(tmp_path, tmp_path)), "--time", "5",
           "--wait"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=cluster.env, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "submitted pretrain as slurm job" in done.stdout and ": succeeded" in done.stdout
    headline = next(line for line in done.stdout.splitlines() if line.startswith('{"run_dir"'))
    assert json.loads(headline)["steps"] == 3  # the job's own output, followed from job.log
    assert RunDir(out).read_summary()["steps"] == 3
    assert "#SBATCH --time=5" in (out / "slurm" / "launch-1.sbatch").read_text()


def test_bench_jobs_measures_each_executor_against_the_direct_run(
    cluster, tmp_path: Path, monkeypatch
) -> None:
    from unit_collect.app.jobs.bench import bench_jobs

    monkeypatch.setenv("STAND_IN_STEPS", "100000")
    config = slurm_config(tmp_path, tmp_path)
    result = bench_jobs(["local", "slurm"], config=config, repeats=1, folder=tmp_path, command=STAND_IN)
    assert [e.executor for e in result.executors] == ["local", "slurm"]
    for timing in (result.direct, *result.executors):
        assert timing.first_step_s > 0 and timing.cancel_s > 0 and len(timing.cancel_samples) == 1
    slurm = result.executors[1]
    assert slurm.overhead_first_step_s == round(slurm.first_step_s - result.direct.first_step_s, 3)
    assert slurm.running_s > 0 and len(slurm.running_samples) == 1
    assert "slurm" in result.report() and list(tmp_path.glob("bench-jobs-*")) == []  # cleaned up
