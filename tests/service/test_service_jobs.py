"""The job queue: SQLite persistence, argv launch, slots, cancel (SIGTERM), failure reasons, resume,
streaming reads, and recovery of jobs orphaned by a server that died."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from unit_collect.app.jobs import JobQueue, JobState, build_job_config
from unit_collect.app.jobs.executor import ExecutorError
from unit_collect.app.jobs.settings import load_settings, make_executor

STAND_IN = [sys.executable, str(Path(__file__).with_name("stand_in_trainer.py"))]


@pytest.fixture
def queue(tmp_path: Path):
    q = JobQueue(tmp_path / "jobs.sqlite", tmp_path / "runs", command=STAND_IN, cancel_grace_s=5, poll_s=0.05)
    q.start()
    yield q
    q.close()


def _config(tmp_path: Path):
    return build_job_config("pretrain", dataset=tmp_path / "ds", overrides={"trainer": {"steps": 3}})


def test_job_runs_with_validated_config_file_and_argv(queue: JobQueue, tmp_path: Path) -> None:
    job = queue.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds", name="first")
    done = queue.wait(job.id, timeout_s=30)
    assert done.state == JobState.SUCCEEDED and done.returncode == 0 and done.attempts == 1
    run = Path(done.run_dir)
    written = json.loads((run / "job_config.json").read_text())
    assert written["trainer"]["steps"] == 3 and written["data"]["dataset"] == str(tmp_path / "ds")
    argv = queue.argv(done)
    assert argv[len(STAND_IN) :] == [
        "train",
        "pretrain",
        str(tmp_path / "ds"),
        "--out",
        str(run),
        "--config",
        str(run / "job_config.json"),
    ]
    records, offset = queue.read_metrics(job.id)
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5]
    assert queue.read_metrics(job.id, offset) == ([], offset)  # streaming: nothing new after the end
    text, _ = queue.read_log(job.id)
    assert "stand-in pretrain" in text
    # The log opens with the command a user can paste, whatever launcher the queue uses.
    assert f"\n$ unit-collect train pretrain {tmp_path / 'ds'} --out {run} --config" in text
    assert queue.read_progress(job.id).state == "done"


def test_local_jobs_run_at_a_lower_priority_unless_the_config_says_otherwise(tmp_path: Path) -> None:
    """The training job leaves the CPU to capture and the dashboard: niceness 10 by default (the
    executor config's ``local: {nice: N}`` sets it; 0 keeps the server's own)."""
    config = tmp_path / "executor.yaml"
    own = os.getpriority(os.PRIO_PROCESS, 0)
    for text, expected in (("", max(own, 10)), ("local: {nice: 0}\n", own)):
        config.write_text(text)
        executor = make_executor("local", load_settings(config))
        folder = tmp_path / f"nice-{expected}"
        q = JobQueue(
            folder / "jobs.sqlite", folder / "runs", command=STAND_IN, poll_s=0.05, executor=executor
        )
        q.start()
        try:
            job = q.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
            assert q.wait(job.id, timeout_s=60).state == JobState.SUCCEEDED
            assert f"stand-in niceness {expected}\n" in q.read_log(job.id)[0]
        finally:
            q.close()
    config.write_text("local: {nice: 25}\n")
    with pytest.raises(ExecutorError, match=r"local\.nice"):
        load_settings(config)


def test_streaming_reads_hold_back_a_line_or_character_still_being_written(
    queue: JobQueue, tmp_path: Path
) -> None:
    job = queue.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds", name="partial")
    run = Path(queue.wait(job.id, timeout_s=30).run_dir)
    _, m_at = queue.read_metrics(job.id)
    _, l_at = queue.read_log(job.id)
    with open(run / "metrics.jsonl", "ab") as f:
        f.write(b'{"step": 99, "loss": 0.')  # a writer mid-line
    assert queue.read_metrics(job.id, m_at) == ([], m_at)
    with open(run / "metrics.jsonl", "ab") as f:
        f.write(b"5}\n")
    records, end = queue.read_metrics(job.id, m_at)
    assert records == [{"step": 99, "loss": 0.5}] and end == (run / "metrics.jsonl").stat().st_size
    degree = "\u00b0".encode()
    with open(run / "job.log", "ab") as f:
        f.write(b"yaw 90" + degree[:1])  # half of a two-byte character
    text, held = queue.read_log(job.id, l_at)
    assert text == "yaw 90" and held == (run / "job.log").stat().st_size - 1
    with open(run / "job.log", "ab") as f:
        f.write(degree[1:] + b"\n")
    assert queue.read_log(job.id, held) == ("\u00b0\n", (run / "job.log").stat().st_size)


def test_one_job_per_slot_in_submission_order(queue: JobQueue, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_STEP_S", "0.2")
    a = queue.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
    b = queue.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
    deadline = time.monotonic() + 20
    while queue.get(a.id).state != JobState.RUNNING and time.monotonic() < deadline:
        time.sleep(0.05)
    assert queue.get(b.id).state == JobState.QUEUED  # one slot: b waits for a
    a_done = queue.wait(a.id, 30)
    b_done = queue.wait(b.id, 30)
    assert a_done.state == b_done.state == JobState.SUCCEEDED
    assert b_done.started_at >= a_done.finished_at


def test_cancel_sends_sigterm_and_resume_continues(queue: JobQueue, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_STEPS", "200")
    monkeypatch.setenv("STAND_IN_STEP_S", "0.05")
    job = queue.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
    deadline = time.monotonic() + 20
    while len(queue.read_metrics(job.id)[0]) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    queue.cancel(job.id)
    cancelled = queue.wait(job.id, 20)
    assert cancelled.state == JobState.CANCELLED and cancelled.returncode == 3  # the trainer's SIGTERM code
    steps_before = queue.read_progress(job.id).step
    assert 3 <= steps_before < 200
    monkeypatch.setenv("STAND_IN_STEPS", str(steps_before + 3))
    queue.resume(job.id)
    resumed = queue.wait(job.id, 30)
    assert resumed.state == JobState.SUCCEEDED and resumed.attempts == 2
    assert queue.argv(resumed)[-1] != "--auto-resume"  # the flag was used once and cleared
    log, _ = queue.read_log(job.id)
    assert f"from step {steps_before} (resume=True)" in log


def test_failed_job_reports_the_trainers_error(queue: JobQueue, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_FAIL_AT", "2")
    job = queue.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
    failed = queue.wait(job.id, 30)
    assert failed.state == JobState.FAILED and failed.error == "loss is NaN"
    with pytest.raises(Exception, match="only queued or running"):
        queue.cancel(job.id)


def test_cancel_a_queued_job_never_starts_it(tmp_path: Path) -> None:
    q = JobQueue(tmp_path / "jobs.sqlite", tmp_path / "runs", command=STAND_IN)  # not started
    job = q.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
    assert q.cancel(job.id).state == JobState.CANCELLED
    q.close()


def test_history_survives_and_orphans_are_marked_interrupted(tmp_path: Path) -> None:
    db, runs = tmp_path / "jobs.sqlite", tmp_path / "runs"
    # A server with a long job is killed (SIGKILL): its job stays 'running' in the database.
    server = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import sys, time\n"
                "from pathlib import Path\n"
                "from unit_collect.app.jobs import JobQueue, build_job_config\n"
                f"q = JobQueue(Path({str(db)!r}), Path({str(runs)!r}), command={STAND_IN!r}, poll_s=0.05)\n"
                f"cfg = build_job_config('pretrain', dataset=Path({str(tmp_path)!r}))\n"
                f"job = q.submit('pretrain', cfg, dataset=Path({str(tmp_path)!r}))\n"
                "q.start()\n"
                "while q.get(job.id).state.value != 'running': time.sleep(0.05)\n"
                "print(job.id, q.get(job.id).pid, flush=True)\n"
                "time.sleep(60)\n"
            ),
        ],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "STAND_IN_STEPS": "100000", "STAND_IN_STEP_S": "0.05"},
    )
    job_id, pid = server.stdout.readline().split()
    server.send_signal(signal.SIGKILL)
    server.wait()
    assert _alive(int(pid))  # the orphaned trainer still runs
    q = JobQueue(db, runs, command=STAND_IN)
    job = q.get(job_id)
    assert job.state == JobState.INTERRUPTED and "resume" in job.error
    deadline = time.monotonic() + 10
    while _alive(int(pid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(int(pid))  # stopped, so a resume never races it
    assert q.resume(job_id).state == JobState.QUEUED
    q.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by init) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_job_stream_over_websocket_until_it_ends(data_dir: Path) -> None:
    from fastapi.testclient import TestClient
    from starlette.websockets import WebSocketDisconnect

    from unit_collect.app.service.app import create_app
    from unit_collect.app.service.settings import ServiceSettings

    settings = ServiceSettings(data_dir=data_dir, sensor="none", mocap="none", viewer=False)
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
        client.app.state.ctx.jobs.command = STAND_IN  # the queue launches the stand-in trainer
        job = client.post("/api/jobs", json={"kind": "pretrain", "dataset": "ds", "name": "streamed"}).json()
        log, metrics, states = "", [], []
        local = {"Host": "127.0.0.1"}  # the test client's WebSocket would say Host: testserver
        with client.websocket_connect(f"/ws/jobs/{job['id']}", headers=dict(local)) as ws:
            try:
                while True:
                    message = ws.receive_json()
                    log += message["log"]
                    metrics += message["metrics"]
                    states.append(message["job"]["state"])
            except WebSocketDisconnect as end:
                assert end.code == 1000
        assert states[-1] == "succeeded" and "stand-in pretrain" in log
        assert [m["step"] for m in metrics] == [1, 2, 3, 4, 5]
        with (
            client.websocket_connect("/ws/jobs/no-such-job", headers=dict(local)) as ws,
            pytest.raises(WebSocketDisconnect) as gone,
        ):
            ws.receive_json()
        assert gone.value.code == 4404


def test_a_diverged_run_with_nan_metrics_streams_strict_json(data_dir: Path) -> None:
    from fastapi.testclient import TestClient
    from starlette.websockets import WebSocketDisconnect

    from unit_collect.app.service.app import create_app
    from unit_collect.app.service.settings import ServiceSettings

    def strict(text: str) -> dict:  # what the browser's JSON.parse accepts: no NaN / Infinity
        return json.loads(text, parse_constant=lambda name: pytest.fail(f"non-JSON constant {name}"))

    settings = ServiceSettings(data_dir=data_dir, sensor="none", mocap="none", viewer=False)
    with TestClient(
        create_app(settings), base_url="http://127.0.0.1", raise_server_exceptions=False
    ) as client:
        client.app.state.ctx.jobs.command = STAND_IN
        job = client.post("/api/jobs", json={"kind": "pretrain", "dataset": "ds", "name": "diverged"}).json()
        run = Path(client.app.state.ctx.jobs.wait(job["id"], timeout_s=30).run_dir)
        # What json.dumps writes for a loss that went to NaN / inf (Python's JSON extension).
        with open(run / "metrics.jsonl", "a") as f:
            f.write(json.dumps({"step": 6, "loss": float("nan"), "lr": float("inf")}) + "\n")
        (run / "summary.json").write_text(json.dumps({"final": float("-inf"), "steps": 6}))
        metrics = []
        with (
            client.websocket_connect(f"/ws/jobs/{job['id']}", headers={"Host": "127.0.0.1"}) as ws,
            contextlib.suppress(WebSocketDisconnect),  # the stream closes after the finished job
        ):
            while True:
                message = strict(ws.receive_text())
                metrics += message["metrics"]
        assert metrics[-1] == {"step": 6, "loss": None, "lr": None}
        assert message["job"]["summary"] == {"final": None, "steps": 6}
        for path in (f"/api/jobs/{job['id']}/metrics", f"/api/jobs/{job['id']}", "/api/jobs"):
            r = client.get(path)
            assert r.status_code == 200, f"{path}: {r.text}"
            strict(r.text)


def _head_config(tmp_path: Path, representation: Path):
    return build_job_config("pose", dataset=tmp_path / "ds", representation=representation)


def test_chained_job_waits_for_its_representation_across_a_restart(tmp_path: Path) -> None:
    db, runs = tmp_path / "jobs.sqlite", tmp_path / "runs"
    q = JobQueue(db, runs, command=STAND_IN, slots=[None, None], poll_s=0.05)  # not started yet
    rep = q.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
    head = q.submit(
        "pose", _head_config(tmp_path, Path(rep.run_dir)), dataset=tmp_path / "ds", depends_on=rep.id
    )
    assert head.state == JobState.QUEUED and head.waiting_for == head.depends_on == rep.id
    q.close()
    q = JobQueue(db, runs, command=STAND_IN, slots=[None, None], poll_s=0.05)  # the server restarted
    assert q.get(head.id).waiting_for == rep.id
    q.start()
    try:
        head_done = q.wait(head.id, 30)
        rep_done = q.get(rep.id)
    finally:
        q.close()
    assert rep_done.state == head_done.state == JobState.SUCCEEDED
    assert head_done.started_at >= rep_done.finished_at  # a second slot was free: it still waited
    assert head_done.waiting_for is None and head_done.depends_on == rep.id


def test_chained_job_ends_when_its_representation_fails_or_is_cancelled(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_FAIL_AT", "2")
    q = JobQueue(tmp_path / "jobs.sqlite", tmp_path / "runs", command=STAND_IN, poll_s=0.05)
    failing = q.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
    dropped = q.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds")
    after_failing = q.submit(
        "pose", _head_config(tmp_path, Path(failing.run_dir)), dataset=tmp_path / "ds", depends_on=failing.id
    )
    after_dropped = q.submit(
        "pose", _head_config(tmp_path, Path(dropped.run_dir)), dataset=tmp_path / "ds", depends_on=dropped.id
    )
    q.cancel(dropped.id)
    with pytest.raises(KeyError, match="no job"):
        q.submit("pretrain", _config(tmp_path), dataset=tmp_path / "ds", depends_on="no-such-job")
    q.start()
    try:
        failed = q.wait(after_failing.id, 30)
        cancelled = q.wait(after_dropped.id, 30)
        assert "--auto-resume" not in q.argv(q.resume(after_failing.id))  # never ran: nothing to resume
    finally:
        q.close()
    assert failed.state == JobState.FAILED and failed.attempts == 0  # never launched
    assert failed.error == f"waited for job {failing.id}, which failed: loss is NaN"
    assert cancelled.state == JobState.CANCELLED and cancelled.attempts == 0
    assert cancelled.error == f"waited for job {dropped.id}, which was cancelled"


def test_api_queues_a_head_behind_a_running_pretraining(data_dir: Path, monkeypatch) -> None:
    from fastapi.testclient import TestClient

    from unit_collect.app.service.app import create_app
    from unit_collect.app.service.settings import ServiceSettings

    monkeypatch.setenv("STAND_IN_STEPS", "400")  # long enough to still run while the head is queued
    settings = ServiceSettings(data_dir=data_dir, sensor="none", mocap="none", viewer=False, job_slots=2)
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
        client.app.state.ctx.jobs.command = STAND_IN
        rep = client.post("/api/jobs", json={"kind": "pretrain", "dataset": "ds"}).json()
        body = {"kind": "pose", "dataset": "ds", "representation": rep["id"]}
        head = client.post("/api/jobs", json=body)
        assert head.status_code == 201, head.text
        assert head.json()["state"] == "queued" and head.json()["waiting_for"] == rep["id"]
        client.post(f"/api/jobs/{rep['id']}/cancel")
        ended = client.app.state.ctx.jobs.wait(head.json()["id"], 30)
        assert ended.state == JobState.CANCELLED and rep["id"] in ended.error
        refused = client.post("/api/jobs", json=body)  # a cancelled representation: resume it first
        assert refused.status_code == 409 and "resume it first" in refused.json()["detail"]


def test_queue_of_an_older_release_gains_the_dependency_column(tmp_path: Path) -> None:
    import sqlite3

    from unit_collect.app.jobs import queue

    old_schema = queue._SCHEMA.split(",\n    depends_on TEXT")[0] + "\n)"
    assert "depends_on" not in old_schema
    db = sqlite3.connect(tmp_path / "jobs.sqlite")
    db.execute(old_schema)
    db.execute(
        "INSERT INTO jobs (id, seq, kind, name, dataset, state, run_dir, created_at) "
        "VALUES ('old-job', 1, 'pretrain', 'old', '/ds', 'succeeded', '/runs/old-job', 0)"
    )
    db.commit()
    db.close()
    q = JobQueue(tmp_path / "jobs.sqlite", tmp_path / "runs", command=STAND_IN)
    old = q.get("old-job")
    assert old.state == JobState.SUCCEEDED and old.depends_on is None and old.waiting_for is None
    head = q.submit(
        "pose", _head_config(tmp_path, Path(old.run_dir)), dataset=tmp_path / "ds", depends_on=old.id
    )
    assert head.depends_on == old.id and head.waiting_for is None  # its representation already succeeded
    q.close()


def test_job_configs_resolve_like_the_cli(tmp_path: Path) -> None:
    """A form override of the paper preset keeps the paper's other trainer defaults (342 epochs), and a
    preset named inside the overrides is applied or refused, never saved as a mere label."""
    from training.config import ConfigError, PretrainConfig, build_config

    form = {"trainer": {"batch_size": 8}}
    cli = build_config(PretrainConfig, preset="paper", flags={**form, "data": {"dataset": str(tmp_path)}})
    job = build_job_config("pretrain", dataset=tmp_path, preset="paper", overrides=form)
    assert job.trainer == cli.trainer and job.trainer.epochs == 342 and job.trainer.batch_size == 8
    same = build_job_config("pretrain", dataset=tmp_path, preset="tiny", overrides={"preset": "tiny"})
    tiny = build_config(PretrainConfig, preset="tiny", flags={"data": {"dataset": str(tmp_path)}})
    assert same.preset == "tiny" and same.model == tiny.model
    with pytest.raises(ConfigError, match="conflicting presets"):
        build_job_config("pretrain", dataset=tmp_path, preset="tiny", overrides={"preset": "small"})


def test_a_real_pretrain_cancelled_in_its_first_seconds_resumes_cleanly(tmp_path: Path) -> None:
    """Issue 10: a tiny pretraining cancelled within seconds of its launch (before it wrote config.json
    or a checkpoint) used to fail on Resume with "cannot resume: ... holds no run (no config.json)". The
    resumed launch passes --auto-resume: it starts the run afresh when there is nothing to continue."""
    from service_helpers import make_dataset

    from training.rundir import RunDir

    dataset = tmp_path / "ds"
    make_dataset(dataset, ["ball", "nut", "ball"])
    config = build_job_config(
        "pretrain", dataset=dataset, preset="tiny", overrides={"trainer": {"steps": 4, "log_every": 2}}
    )
    q = JobQueue(tmp_path / "jobs.sqlite", tmp_path / "runs", poll_s=0.05)  # the real `unit-collect train`
    q.start()
    try:
        job = q.submit("pretrain", config, dataset=dataset)
        deadline = time.monotonic() + 30
        while q.get(job.id).state != JobState.RUNNING and time.monotonic() < deadline:
            time.sleep(0.02)
        q.cancel(job.id)  # still importing torch: nothing of the run is written yet
        cancelled = q.wait(job.id, 60)
        assert cancelled.state == JobState.CANCELLED
        run = RunDir(cancelled.run_dir)
        assert not run.can_resume()  # the case of the issue: no checkpoint to resume from
        resumed = q.wait(q.resume(job.id).id, 300)
        assert resumed.state == JobState.SUCCEEDED, (resumed.error, q.read_log(job.id)[0][-3000:])
        assert "--auto-resume" in q.read_log(job.id)[0]
        assert run.read_progress().state == "done" and run.read_summary()["steps"] == 4
    finally:
        q.close()
