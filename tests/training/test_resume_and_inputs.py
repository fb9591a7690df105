"""Resume past the end, resume with other inputs, inputs checked before the run directory exists, label
and pose keys of the wrong kind, and config bounds (the faults a new-user trial found)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from training_helpers import metrics_of, run_cli, train_tiny, write_episodes

from training.classify import classify_task
from training.config import (
    HEAD_PRESETS,
    ClassifyConfig,
    ConfigError,
    PoseConfig,
    PretrainConfig,
    build_config,
    validate_config,
)
from training.data import DataError
from training.pretrain import run_pretrain
from training.rundir import RunDir, RunDirError, write_json_atomic
from unit_collect.core import conventions as cv
from unit_collect.core.store import EpisodeMeta


def _files(run: Path) -> dict[str, bytes]:
    return {name: (run / name).read_bytes() for name in ("config.json", "summary.json", "metrics.jsonl")}


@pytest.fixture
def finished_copy(pretrained: Path, tmp_path: Path) -> Path:
    """A copy of the finished 100-step tiny pretraining run (the fixture itself stays untouched)."""
    return Path(shutil.copytree(pretrained, tmp_path / "copy"))


def test_resuming_a_finished_run_changes_nothing_and_reports_its_summary(
    finished_copy: Path, pose_store: Path
) -> None:
    before = _files(finished_copy)
    summary = json.loads(before["summary.json"])
    assert summary["final_eval"]  # the run evaluated at its end
    r = run_cli("train", "pretrain", pose_store, "--out", finished_copy, "--resume")
    assert r.exit_code == 0, r.output
    headline = json.loads(r.output.strip().splitlines()[-1])
    assert headline["steps"] == 100 and headline["probe_l1"] == summary["final_eval"]["probe_l1"]
    assert _files(finished_copy) == before
    assert RunDir(finished_copy).read_progress().state == "done"


def test_resume_with_fewer_steps_than_done_is_refused_and_keeps_the_run(
    finished_copy: Path, pose_store: Path
) -> None:
    before = _files(finished_copy)
    r = run_cli("train", "pretrain", pose_store, "--out", finished_copy, "--resume", "--steps", "60")
    assert r.exit_code == 2, r.output
    assert "it is at step 100, beyond the 60 steps asked for" in r.output and "Traceback" not in r.output
    assert _files(finished_copy) == before
    progress = RunDir(finished_copy).read_progress()
    assert progress.state == "done" and progress.step == 100 and progress.total_steps == 100


def test_a_run_stopped_at_its_last_step_evaluates_and_keeps_its_metrics_on_resume(
    pretrained: Path, pose_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "pose"
    r = train_tiny(
        "pose", pose_store, out, "--representation", pretrained, "--steps", "3", "--set", "data.max_frames=10"
    )
    assert r.exit_code == 0, r.output
    run = RunDir(out)
    assert run.read_summary()["split"]["train_frames"] == 10
    # As after a SIGTERM at a step without evaluation: no final evaluation, no summary, cancelled.
    state = torch.load(run.latest_checkpoint, weights_only=False)
    state["last_eval"], state["last_eval_step"] = {}, None
    torch.save(state, run.latest_checkpoint)
    run.summary_path.unlink()
    progress = run.read_progress()
    progress.state = "cancelled"
    run.write_progress(progress)
    evals_before = len(metrics_of(out, "eval"))
    r = run_cli("train", "pose", pose_store, "--out", out, "--resume", "--steps", "3")
    assert r.exit_code == 0, r.output
    summary = run.read_summary()
    assert summary["steps"] == 3 and "rot_mae_rad" in summary["last_eval"] and summary["final"]
    assert len(metrics_of(out, "eval")) == evals_before + 1  # it evaluated before marking done
    assert run.read_progress().state == "done"
    # Finished now, with its evaluation stored in the checkpoint: a summary rebuilt on resume has it.
    run.summary_path.unlink()
    progress = run.read_progress()
    progress.state = "cancelled"
    run.write_progress(progress)
    r = run_cli("train", "pose", pose_store, "--out", out, "--resume")
    assert r.exit_code == 0, r.output
    assert run.read_summary()["last_eval"] == summary["last_eval"]
    # Another representation or dataset on resume is refused, naming both values.
    r = run_cli("train", "pose", pose_store, "--out", out, "--resume", "--representation", tmp_path)
    assert r.exit_code == 2 and f"representation: {pretrained} -> {tmp_path}" in r.output, r.output
    r = run_cli("train", "pose", tmp_path / "other", "--out", out, "--resume")
    assert r.exit_code == 2 and f"data.dataset: {pose_store} -> {tmp_path / 'other'}" in r.output
    # ... and so is resuming it as another job.
    r = run_cli("train", "pretrain", pose_store, "--out", out, "--resume")
    assert r.exit_code == 2 and "is a pose run, not a pretrain run" in r.output, r.output
    assert "Extra inputs" not in r.output
    # Paths are kept absolute: the same files named relative to another working directory are the same
    # inputs, and the same relative name somewhere else is another input.
    monkeypatch.chdir(pose_store.parent)
    r = run_cli("train", "pose", pose_store.name, "--out", out, "--resume")
    assert r.exit_code == 0, r.output
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(pose_store, elsewhere / pose_store.name)
    monkeypatch.chdir(elsewhere)
    r = run_cli("train", "pose", pose_store.name, "--out", out, "--resume")
    assert r.exit_code == 2 and f"data.dataset: {pose_store} -> {elsewhere / pose_store.name}" in r.output


def test_two_processes_write_one_complete_run_directory(pose_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    exe = str(Path(sys.executable).with_name("unit-collect"))
    cmd = [exe, "train", "pretrain", str(pose_store), "--out", str(out), "--preset", "tiny", "--steps", "4",
           "--device", "cpu", "--nproc-per-node", "2", "--set", "image_every=4"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    assert "never saved a checkpoint" not in done.stderr  # rank 1 did not clear rank 0's files
    run = RunDir(out)
    assert run.read_config()["trainer"]["steps"] == 4
    assert run.read_progress().state == "done" and run.read_summary()["steps"] == 4


def test_only_rank_0_prepares_the_run_directory(
    pose_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Deterministic form of the race above: rank 0 has just written a fresh run's config.json (no
    # checkpoint yet) when rank 1 starts; rank 1 must not clear it as the leftovers of a failed run.
    cfg = build_config(PretrainConfig, preset="tiny", flags={"data": {"dataset": str(pose_store)}})
    cfg.trainer.steps = 1
    out = tmp_path / "run"
    run = RunDir(out)
    run.prepare(resume=False)
    run.write_config(cfg)
    monkeypatch.setenv("RANK", "1")
    run_pretrain(cfg, out)
    assert run.read_config()["trainer"]["steps"] == 1
    assert not run.has_checkpoint()  # rank 1 writes nothing of its own


def _label_store(path: Path, labels: tuple[int, ...]) -> Path:
    """One tiny episode per label value (label key per frame), plus a float and a vector key."""

    def episode(e: int, value: int) -> tuple[dict[str, np.ndarray], EpisodeMeta]:
        return {
            cv.TACTILE_KEY: np.full((3, *cv.TACTILE_SHAPE), 100 + e, np.uint8),
            cv.LABEL_KEY: np.full(3, value, np.int64),
            cv.TIMESTAMP_KEY: 1.7e9 + e * 10 + np.arange(3.0),
            cv.POSE6D_KEY: np.zeros((3, 7), np.float32),
        }, EpisodeMeta(object=f"obj{e}")

    return write_episodes(path, (episode(e, v) for e, v in enumerate(labels)), durable=False)


def _classify_cfg(store: Path, *overrides: str) -> ClassifyConfig:
    return build_config(
        ClassifyConfig,
        preset="tiny",
        presets=HEAD_PRESETS,
        flags={"data": {"dataset": str(store)}, "backbone": "cnn-scratch"},
        overrides=list(overrides),
    )


def test_any_integer_labels_map_to_distinct_classes(tmp_path: Path) -> None:
    store = _label_store(tmp_path / "neg", (-1, 1, -1, 7))
    task = classify_task(_classify_cfg(store))
    assert task.summary_extra["classes"] == ["-1", "1", "7"] and task.out_dim == 3
    targets = task.target_fn({cv.LABEL_KEY: torch.tensor([[-1], [1], [7], [-1]])})
    assert targets.tolist() == [0, 1, 2, 0]


def test_label_keys_of_the_wrong_kind_or_misspelt_are_clear_errors(tmp_path: Path) -> None:
    store = _label_store(tmp_path / "kinds", (0, 1))
    for key, text in (("timestamp", "() float64"), ("6Dpose", "(7,) float32")):
        with pytest.raises(DataError, match=rf"label_key '{key}' holds {re.escape(text)}.*per frame: label"):
            classify_task(_classify_cfg(store, f"label_key={key}"))
    with pytest.raises(DataError, match=r"label_key 'lable' is not in the store; keys with one integer"):
        classify_task(_classify_cfg(store, "label_key=lable"))


def test_wrong_kind_keys_and_bad_inputs_fail_before_the_run_dir_exists(
    pretrained: Path, pose_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "never"
    rep = ("--representation", pretrained, "--steps", "2")
    cases = [
        (("pretrain", pose_store, "--set", "data.image_key=3Dpose"), "(4,) float32 per frame, not (H, W, 3)"),
        (("pose", pose_store, *rep, "--task", "6d", "--set", "pose_key=3Dpose"), "needs a float vector of 7"),
        (("pose", pose_store, *rep, "--set", "split.val_ratio=0"), "no val episode to evaluate on"),
        (("pretrain", pose_store, "--lpips", tmp_path / "absent.pth"), "LPIPS weights not found"),
        (("pretrain", pose_store, "--other", tmp_path / "nostore"), "cannot open the --other store"),
        (("pose", pose_store, "--steps", "2"), "backbone 'unit' needs representation"),
    ]  # fmt: skip
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint at all")
    cases.append(
        (("pretrain", pose_store, "--lpips", garbage), f"cannot read LPIPS weights {garbage}: not a")
    )
    for (command, store, *args), text in cases:
        r = train_tiny(command, store, out, *args)
        assert r.exit_code == 2 and text in r.output, (command, args, r.output)
        assert "Traceback" not in r.output and "<root>" not in r.output and "weights_only" not in r.output
        assert len(r.output.strip().splitlines()) <= 3, r.output
        assert not out.exists(), (command, args)
    # A GPU asked for but absent (forced absent here, whatever this machine has).
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    r = train_tiny("pretrain", pose_store, out, "--device", "cuda")
    assert r.exit_code == 2 and "--device cuda was asked for but torch sees no CUDA device" in r.output
    assert not out.exists()
    afile = tmp_path / "afile"
    afile.write_text("x")
    r = train_tiny("pretrain", pose_store, afile, "--steps", "2")
    assert r.exit_code == 2 and "is a file, not a run directory" in r.output, r.output
    for bench in ("train", "policy"):
        r = run_cli("bench", bench, "--preset", "huge")
        assert r.exit_code == 2 and "unknown preset 'huge'" in r.output, (bench, r.output)


def test_head_runs_have_no_images_folder_and_summaries_are_plain_json(
    pretrained: Path, mixed_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cls"
    r = train_tiny("classify", mixed_store, out, "--representation", pretrained, "--steps", "2")
    assert r.exit_code == 0, r.output
    assert not RunDir(out).images_dir.exists()
    assert RunDir(out).read_summary()["classes"] == ["bar", "disc"]
    path = tmp_path / "numpy.json"
    write_json_atomic(path, {"names": [np.str_("ball")], "n": np.int64(3), "x": np.float32(0.5)})
    assert json.loads(path.read_text()) == {"names": ["ball"], "n": 3, "x": 0.5}
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_preset_is_applied_wherever_it_is_named(tmp_path: Path) -> None:
    data = {"data": {"dataset": "d"}}
    # A flag setting one trainer field keeps the paper schedule's others (342 epochs).
    cfg = build_config(PretrainConfig, flags={**data, "trainer": {"device": "cpu", "batch_size": 4}})
    assert (cfg.trainer.epochs, cfg.trainer.batch_size, cfg.trainer.device) == (342, 4, "cpu")
    cfg = build_config(PretrainConfig, flags=data, overrides=["preset=tiny"])
    assert cfg.preset == "tiny" and cfg.model.ch == 16 and cfg.model.image_size == (32, 40)
    small = tmp_path / "small.json"
    small.write_text(json.dumps({"preset": "small"}))
    cfg = build_config(PretrainConfig, file=small, flags=data)
    assert cfg.preset == "small" and cfg.model.ch == 64
    with pytest.raises(ConfigError, match="conflicting presets: --preset tiny, --config small"):
        build_config(PretrainConfig, preset="tiny", file=small, flags=data)
    r = run_cli("train", "describe", "--set", "preset=tiny", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["parameters"]["encoder"] < 1_000_000
    r = run_cli("train", "policy", tmp_path, "--representation", tmp_path, "--out", tmp_path / "p",
                "--tiny", "--preset", "paper")  # fmt: skip
    assert r.exit_code == 2 and "--tiny means --preset tiny; it conflicts with --preset paper" in r.output


@pytest.mark.parametrize(
    ("model", "data", "where"),
    [
        (PretrainConfig, {"optim": {"betas": [1.5, 0.9]}}, "optim.betas.0"),
        (PretrainConfig, {"model": {"ch_mult": [0, 1]}}, "model.ch_mult.0"),
        (PretrainConfig, {"trainer": {"steps": 10**8}}, "trainer.steps"),
        (PretrainConfig, {"trainer": {"epochs": 10**6}}, "trainer.epochs"),
        (PoseConfig, {"head": {"channels": [0, 16]}, "backbone": "cnn-scratch"}, "head.channels.0"),
        (PoseConfig, {"head": {"mlp": [-3]}, "backbone": "cnn-scratch"}, "head.mlp.0"),
    ],
)
def test_out_of_bounds_fields_are_config_errors_naming_the_field(model: type, data: dict, where: str) -> None:
    with pytest.raises(ConfigError, match=rf"{re.escape(where)}:"):
        validate_config(model, {"data": {"dataset": "d"}, **data})


def test_a_second_job_on_a_live_run_dir_is_refused_until_the_first_dies(tmp_path: Path) -> None:
    """Two jobs writing one run directory interleave metrics and replace each other's files: the second
    is refused, naming the holder; the lock dies with its process, even by SIGKILL."""
    run_path = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from training.rundir import RunDir; "
            f"RunDir({str(run_path)!r}).prepare(resume=False); print('ready', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "ready"
        (run_path / "config.json").write_text("{}")  # the live job's first file
        with pytest.raises(
            RunDirError, match=rf"being written by another process \(pid {holder.pid} .*another --out"
        ):
            RunDir(run_path).prepare(resume=False)
        assert (run_path / "config.json").is_file()  # refused before clearing anything
    finally:
        holder.kill()
        holder.wait(timeout=10)
    RunDir(run_path).prepare(resume=False)  # the killed holder's lock is gone
    assert not (run_path / "config.json").exists()  # a run without a checkpoint is started afresh
