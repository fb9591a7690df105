"""Pretraining end to end on a small real store: run directory, learning, determinism, resume, SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
import torch
from training_helpers import metrics_of, run_cli, train_tiny

from training.rundir import RunDir


def test_pretrain_writes_the_run_directory_and_learns(pretrained: Path) -> None:
    run = RunDir(pretrained)
    config = run.read_config()
    assert config["job"] == "pretrain" and config["preset"] == "tiny"
    progress = run.read_progress()
    assert progress.state == "done" and progress.fraction == 1.0 and progress.step == 100
    assert run.latest_checkpoint.is_file() and run.best_checkpoint.is_file()
    summary = run.read_summary()
    assert summary["steps"] == 100 and summary["model"]["latent_shape"] == [3, 16, 20]
    # Reconstruction error falls clearly: last logged window well below the first.
    lines = metrics_of(pretrained)
    assert lines[-1]["rec_l1"] < 0.5 * lines[0]["rec_l1"], (lines[0]["rec_l1"], lines[-1]["rec_l1"])
    # From disc_start (50) the GAN terms are logged, with the adaptive weight.
    assert "d_weight" in lines[-1] and "d_loss" in lines[-1] and "d_weight" not in lines[0]
    # Image grids with the step in the name: ground truth over reconstruction, latent as RGB.
    for name in ("reconstruction", "latent"):
        path = run.image_path(name, 100)
        img = cv2.imread(str(path))
        assert img is not None and img.shape[2] == 3, path


def test_other_objects_grid_and_no_vq_no_disc_ablation(
    mixed_store: Path, pose_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / "ablation"
    args = ("--steps", "6", "--no-vq", "--no-disc", "--other", pose_store, "--set", "image_every=6")
    result = train_tiny("pretrain", mixed_store, out, *args)
    assert result.exit_code == 0, result.output
    cfg = RunDir(out).read_config()
    assert cfg["model"]["use_vq"] is False and cfg["disc"]["enabled"] is False
    state = torch.load(RunDir(out).latest_checkpoint, weights_only=False)
    assert "disc" not in state and not any(k.startswith("quantize.") for k in state["model"])
    grid = cv2.imread(str(RunDir(out).image_path("reconstruction", 6)))
    # Four rows (train object GT/recon, other-object GT/recon), each 32 px high, enlarged x4.
    assert grid.shape[0] == 4 * 32 * 4
    summary = RunDir(out).read_summary()
    assert "probe_l1_other_objects" in summary["final_eval"]
    assert not list(RunDir(out).images_dir.glob(".*.tmp"))  # images written through temp files


def test_two_runs_are_identical_and_resume_continues_exactly(pose_store: Path, tmp_path: Path) -> None:
    common = [
        "train",
        "pretrain",
        str(pose_store),
        "--preset",
        "tiny",
        "--device",
        "cpu",
        "--set",
        "trainer.log_every=2",
        "--set",
        "trainer.checkpoint_every=100",
        "--set",
        "disc.disc_start=4",
    ]
    full, part = tmp_path / "full", tmp_path / "part"
    r = run_cli(*common, "--out", full, "--steps", "12")
    assert r.exit_code == 0, r.output
    r = run_cli(*common, "--out", part, "--steps", "6")
    assert r.exit_code == 0, r.output
    r = run_cli("train", "pretrain", pose_store, "--out", part, "--resume", "--steps", "12")
    assert r.exit_code == 0, r.output
    a, b = metrics_of(full), metrics_of(part)
    assert [m["step"] for m in b] == [2, 4, 6, 8, 10, 12]
    keys = ("rec_l1", "codebook", "loss", "g_loss", "d_loss")
    for x, y in zip(a, b, strict=True):
        assert x["step"] == y["step"]
        for k in keys:
            assert (k in x) == (k in y)
            if k in x:
                assert x[k] == y[k], (x["step"], k, x[k], y[k])
    wa = torch.load(RunDir(full).latest_checkpoint, weights_only=False)["model"]
    wb = torch.load(RunDir(part).latest_checkpoint, weights_only=False)["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_existing_run_needs_resume_and_architecture_changes_are_refused(
    pretrained: Path, pose_store: Path
) -> None:
    r = train_tiny("pretrain", pose_store, pretrained)
    assert r.exit_code == 2 and "--resume" in r.output
    r = run_cli(
        "train",
        "pretrain",
        pose_store,
        "--out",
        pretrained,
        "--resume",
        "--steps",
        "101",
        "--set",
        "model.ch=32",
    )
    assert r.exit_code == 2
    assert "trained with another architecture" in r.output and "model.ch: 16 -> 32" in r.output


def test_sigterm_leaves_a_resumable_checkpoint(pose_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    exe = Path(sys.executable).with_name("unit-collect")
    proc = subprocess.Popen(
        [
            str(exe),
            "train",
            "pretrain",
            str(pose_store),
            "--out",
            str(out),
            "--preset",
            "tiny",
            "--steps",
            "100000",
            "--set",
            "trainer.checkpoint_every=100000",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    run = RunDir(out)
    deadline = time.time() + 90
    while time.time() < deadline:
        p = run.read_progress() if run.progress_path.is_file() else None
        if p is not None and p.step >= 3:
            break
        time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail("the job did not start training in time")
    proc.send_signal(signal.SIGTERM)
    output = proc.communicate(timeout=60)[0].decode()
    assert proc.returncode == 3, output
    assert "cancelled: stopped at step" in output and "error" not in output.lower(), output
    progress = run.read_progress()
    assert progress.state == "cancelled" and "resumable" in progress.message
    state = torch.load(run.latest_checkpoint, weights_only=False)
    assert state["step"] == progress.step >= 3
    r = run_cli("train", "pretrain", pose_store, "--out", out, "--resume", "--steps", str(state["step"] + 2))
    assert r.exit_code == 0, r.output
    assert run.read_progress().state == "done"
    assert json.loads(r.output.strip().splitlines()[-1])["steps"] == state["step"] + 2
