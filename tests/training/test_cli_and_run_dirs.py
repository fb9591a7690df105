"""The `unit-collect train` commands through the installed console script, run-directory reuse, resume
guards and how user errors are reported (one line, no traceback)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from training_helpers import pose_frame, run_cli, train_tiny, write_episodes

from training.config import PretrainConfig, build_config
from training.rundir import RunDir
from training.trainer import run_job
from unit_collect.core import conventions as cv
from unit_collect.core.store import EpisodeMeta

EXE = str(Path(sys.executable).with_name("unit-collect"))
COMMANDS = ("pretrain", "pose", "classify", "policy", "describe")


def _console(*args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_train_command_has_help_from_the_console_script(command: str) -> None:
    done = _console("train", command, "--help", timeout=60)
    assert done.returncode == 0, done.stderr
    assert "Usage:" in done.stdout and f"train {command}" in done.stdout
    if command != "describe":
        assert "--resume" in done.stdout and "--set" in done.stdout


# pretrain and policy run through the console script in test_pretrain.py / test_policy_job.py.
@pytest.mark.slow
@pytest.mark.parametrize("command", ("describe", "pose", "classify"))
def test_train_commands_run_for_real_from_the_console_script(
    command: str, pretrained: Path, pose_store: Path, mixed_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / command
    if command == "describe":
        done = _console("train", "describe", "--preset", "tiny", "--json")
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout)["latent_shape"] == [3, 16, 20]
        return
    store = pose_store if command == "pose" else mixed_store
    done = _console(
        "train", command, store, "--representation", pretrained, "--out", out, "--preset", "tiny",
        "--steps", "2",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["steps"] == 2
    assert RunDir(out).read_progress().state == "done"


def test_bad_inputs_are_refused_before_the_run_dir_exists(
    pretrained: Path, pose_store: Path, tmp_path: Path
) -> None:
    missing = tmp_path / "no_such_store"
    for command, extra in (("pretrain", ()), ("pose", ("--representation", pretrained))):
        out = tmp_path / f"missing_{command}"
        r = train_tiny(command, missing, out, *extra, "--steps", "2")
        assert r.exit_code == 2 and "does not exist" in r.output, r.output
        assert not out.exists()
    out = tmp_path / "X5"
    r = train_tiny("pose", pose_store, out, "--representation", tmp_path / "NOPE", "--steps", "2")
    assert r.exit_code == 2 and "NOPE" in r.output and "Traceback" not in r.output
    assert not out.exists()
    r = train_tiny("pose", pose_store, out, "--representation", pretrained, "--steps", "2")
    assert r.exit_code == 0, r.output


def test_a_run_that_never_saved_a_checkpoint_is_replaced_not_refused(
    pose_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / "failed"
    r = train_tiny("pretrain", pose_store, out, "--steps", "2", "--lpips", tmp_path / "no_weights.pth")
    assert r.exit_code == 2 and not out.exists()  # the weights are checked before the run dir is made
    # A run that failed inside the job, after its run dir was made (as a crash during setup leaves it).
    cfg = build_config(PretrainConfig, preset="tiny", flags={"data": {"dataset": str(pose_store)}})
    run = RunDir(out)
    run.prepare(resume=False)
    run.write_config(cfg)

    def crash() -> dict:
        raise RuntimeError("setup crashed")

    with pytest.raises(RuntimeError):
        run_job(run, crash)
    assert run.read_progress().state == "failed" and not run.has_checkpoint()
    r = train_tiny("pretrain", pose_store, out, "--steps", "2", "--resume")
    assert r.exit_code == 2 and "never saved a checkpoint" in r.output and "without --resume" in r.output
    r = train_tiny("pretrain", pose_store, out, "--steps", "2")
    assert r.exit_code == 0, r.output
    assert run.read_progress().state == "done" and run.latest_checkpoint.is_file()
    log = run.log_path.read_text()
    assert "never saved a checkpoint" in log and "setup crashed" not in log  # the old log was replaced
    r = train_tiny("pretrain", pose_store, out, "--steps", "2")
    assert r.exit_code == 2 and "already holds a run" in r.output  # it has a checkpoint now


def test_resume_refuses_another_preset_or_architecture(pretrained: Path, pose_store: Path) -> None:
    base = ("train", "pretrain", pose_store, "--out", pretrained, "--resume", "--steps", "101")
    r = run_cli(*base, "--preset", "paper")
    assert r.exit_code == 2
    assert f"run {pretrained} was trained with preset tiny; drop --preset or start a new run" in r.output
    r = run_cli(*base, "--no-vq")
    assert r.exit_code == 2 and "model.use_vq: True -> False" in r.output
    assert json.loads((pretrained / "summary.json").read_text())["steps"] == 100  # untouched


def test_a_corrupt_checkpoint_is_one_line_without_traceback(
    pretrained: Path, pose_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / "corrupt"
    shutil.copytree(pretrained, out)
    RunDir(out).latest_checkpoint.write_bytes(b"not a checkpoint")
    r = run_cli("train", "pretrain", pose_store, "--out", out, "--resume", "--steps", "101")
    assert r.exit_code == 2 and "cannot read checkpoint" in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
    # Refused before the run is touched: its files stay those of the finished run.
    for name in ("config.json", "summary.json", "progress.json", "train.log"):
        assert (out / name).read_bytes() == (pretrained / name).read_bytes(), name


def test_an_internal_failure_keeps_its_traceback(tmp_path: Path) -> None:
    run = RunDir(tmp_path / "crash")

    def body() -> dict:
        raise ZeroDivisionError("a real bug")

    with pytest.raises(ZeroDivisionError):
        run_job(run, body)
    assert "Traceback" in run.log_path.read_text()
    progress = run.read_progress()
    assert progress.state == "failed" and progress.last_error == "ZeroDivisionError: a real bug"


def test_the_missing_key_hints_work_when_followed(pretrained: Path, tmp_path: Path) -> None:
    """A store with other key names: each error names the --set that fixes it, and following it works."""
    rng = np.random.default_rng(1)

    def episode(e: int) -> tuple[dict[str, np.ndarray], EpisodeMeta]:
        yaw = rng.uniform(-1, 1, 6)
        quat = np.stack([np.zeros(6), np.zeros(6), np.sin(yaw / 2), np.cos(yaw / 2)], 1)
        pose6 = np.concatenate([np.zeros((6, 3)), quat], 1).astype(np.float32)
        images = np.stack([pose_frame(a, 0.0, 0.0, "bar") for a in yaw])
        return {"gel": images, "pose_alt": pose6}, EpisodeMeta(object="bar")

    store = write_episodes(tmp_path / "renamed", (episode(e) for e in range(4)), durable=False)
    args = ["--representation", str(pretrained), "--task", "6d", "--steps", "2"]
    fixes: list[str] = []
    for _ in range(3):
        r = train_tiny("pose", store, tmp_path / f"run{len(fixes)}", *args, *fixes)
        if r.exit_code == 0:
            break
        assert r.exit_code == 2, r.output
        field = re.search(r"--set (\S+)=KEY", r.output).group(1)
        missing = re.search(r"needs key\(s\) (\S+),", r.output).group(1)
        fixes += ["--set", f"{field}={'gel' if missing == cv.TACTILE_KEY else 'pose_alt'}"]
    assert r.exit_code == 0, r.output
    assert fixes == ["--set", "data.image_key=gel", "--set", "pose_key=pose_alt"]
