"""Pose and classification heads end to end on small real stores, and the from-scratch baselines."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from training_helpers import metrics_of, run_cli, train_tiny, write_pose_store

from training.config import HeadConfig
from training.pose import quaternion_angle_loss
from training.pose_head import PoseHead, count_trainable
from training.rundir import RunDir
from training.vqgan import CheckpointError, load_encoder
from unit_collect.core.splits import SplitConfig, make_split, save_split
from unit_collect.core.store import EpisodeStore


def test_paper_head_has_about_2_08_m_parameters() -> None:
    head = PoseHead((3, 16, 20), 4, HeadConfig())
    assert abs(count_trainable(head) - 2.08e6) / 2.08e6 < 0.005
    assert head(torch.zeros(2, 3, 16, 20)).shape == (2, 4)


def test_angle_loss_is_sign_invariant_and_exact() -> None:
    yaw = torch.tensor([0.3, -1.2])
    q = torch.stack([torch.zeros(2), torch.zeros(2), torch.sin(yaw / 2), torch.cos(yaw / 2)], 1)
    ident = torch.tensor([[0.0, 0, 0, 1], [0.0, 0, 0, 1]])
    assert torch.allclose(quaternion_angle_loss(ident, q), yaw.abs().mean(), atol=1e-4)
    assert torch.allclose(quaternion_angle_loss(-q * 3, q), torch.tensor(0.0), atol=2e-3)


def test_load_encoder_gives_the_pre_quant_latent(pretrained: Path) -> None:
    enc = load_encoder(pretrained)
    state = torch.load(RunDir(pretrained).best_checkpoint, weights_only=False)
    from training.config import PretrainConfig
    from training.vqgan import VQGAN

    model = VQGAN(PretrainConfig.model_validate(state["config"]).model)
    model.load_state_dict(state["model"])
    x = torch.rand(2, 3, 128, 160)  # loader size; the encoder resizes to its training size (32x40)
    z = enc(x)
    assert z.shape == (2, 3, 16, 20)
    small = torch.nn.functional.interpolate(x, size=(32, 40), mode="bilinear", align_corners=False)
    assert torch.allclose(z, model.quant_conv(model.encoder(small)), atol=1e-6)
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.training  # frozen stays in eval mode


def test_pose_3d_beats_a_constant_predictor_on_held_out_episodes(
    pretrained: Path, pose_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / "pose3d"
    r = train_tiny("pose", pose_store, out, "--representation", pretrained, "--task", "3d")
    assert r.exit_code == 0, r.output
    run = RunDir(out)
    summary = run.read_summary()
    evals = metrics_of(out, "eval")
    assert len(evals) == 10  # 20 epochs, every 2
    # final metric = mean of the last three (tiny preset's final_last_n) evaluations
    assert summary["final"]["rot_mae_rad"] == pytest.approx(np.mean([e["rot_mae_rad"] for e in evals[-3:]]))
    assert "made (not saved)" in summary["split"]["source"]  # the store has no saved split
    assert summary["final"]["rot_mae_rad"] < 0.6 * summary["constant_baseline"]["rot_mae_rad"], summary
    assert run.read_progress().state == "done" and run.best_checkpoint.is_file()


def test_pose_6d_reports_labelled_position_errors_on_the_saved_split(
    pretrained: Path, pose_store: Path, tmp_path: Path
) -> None:
    store_copy = tmp_path / "store"
    import shutil

    shutil.copytree(pose_store, store_copy)
    store = EpisodeStore.open(store_copy, mode="a")
    try:
        split = make_split(store, SplitConfig(mode="unit", val_ratio=0.25, seed=1))
        save_split(store, split)
    finally:
        store.close()
    out = tmp_path / "pose6d"
    args = ("--representation", pretrained, "--task", "6d", "--epochs", "2", "--eval-every", "1")
    r = train_tiny("pose", store_copy, out, *args)
    assert r.exit_code == 0, r.output
    summary = RunDir(out).read_summary()
    assert summary["split"]["source"] == "saved" and summary["split"]["eval_episodes"] == len(split.val)
    for key in ("rot_mae_rad", "pos_mae_mm_x", "pos_mae_mm_y", "pos_mae_mm_z", "pos_mae_mm", "pos_euclid_mm"):
        assert key in summary["final"]
    assert summary["final"]["pos_euclid_mm"] >= summary["final"]["pos_mae_mm"] > 0
    # Resume with a longer schedule: the saved task/backbone stay, the step counter continues.
    r = run_cli("train", "pose", store_copy, "--out", out, "--resume", "--epochs", "3")
    assert r.exit_code == 0, r.output
    resumed = RunDir(out).read_summary()
    assert resumed["task"] == "6d" and resumed["steps"] == summary["steps"] * 3 // 2
    assert [m["epoch"] for m in metrics_of(out, "eval")] == [1, 2, 3]


@pytest.mark.parametrize("backbone", ["cnn-scratch", "resnet34-scratch"])
def test_from_scratch_baselines_train_end_to_end(
    backbone: str, pretrained: Path, pose_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / backbone
    # cnn-scratch takes the encoder architecture (not the weights) of --representation: tiny here.
    args = ["--representation", str(pretrained)] if backbone == "cnn-scratch" else []
    r = train_tiny(
        "pose", pose_store, out, "--backbone", backbone, "--steps", "2", "--batch-size", "2", *args
    )
    assert r.exit_code == 0, r.output
    summary = RunDir(out).read_summary()
    assert summary["backbone"] == backbone and summary["steps"] == 2
    tiny_encoder_and_head = 23_183 + 26_468
    assert summary["trainable_parameters"] == (
        21_301_220 if backbone == "resnet34-scratch" else tiny_encoder_and_head
    )


def test_classify_from_episode_metadata_and_finetune(
    pretrained: Path, mixed_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cls"
    args = ("--representation", pretrained, "--epochs", "40", "--eval-every", "4")
    r = train_tiny("classify", mixed_store, out, *args)
    assert r.exit_code == 0, r.output
    summary = RunDir(out).read_summary()
    assert summary["classes"] == ["bar", "disc"] and "episode metadata" in summary["label_source"]
    assert summary["final"]["accuracy"] >= summary["constant_baseline"]["accuracy"] + 0.5, summary
    ft = tmp_path / "cls_ft"
    r = train_tiny("classify", mixed_store, ft, "--representation", pretrained, "--finetune", "--steps", "3")
    assert r.exit_code == 0, r.output
    fsum = RunDir(ft).read_summary()
    assert fsum["finetune"] is True and fsum["trainable_parameters"] > summary["trainable_parameters"]
    assert json.loads(r.output.strip().splitlines()[-1])["steps"] == 3


def test_load_encoder_refuses_other_checkpoints(pretrained: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="does not exist"):
        load_encoder(tmp_path / "nothing.pt")
    with pytest.raises(CheckpointError, match="without checkpoints"):
        load_encoder(tmp_path)
    bad = tmp_path / "bad.pt"
    state = torch.load(RunDir(pretrained).best_checkpoint, weights_only=False)
    state["model"] = {k: v for k, v in state["model"].items() if not k.startswith("quant_conv.")}
    torch.save(state, bad)
    with pytest.raises(CheckpointError, match="missing"):
        load_encoder(bad)


def test_classify_reads_the_label_key_when_present(pretrained: Path, tmp_path: Path) -> None:
    data = write_pose_store(
        tmp_path / "labelled", episodes=4, frames=8, objects=("bar", "disc"), label_key=True
    )
    out = tmp_path / "cls_key"
    r = train_tiny("classify", data, out, "--representation", pretrained, "--steps", "4")
    assert r.exit_code == 0, r.output
    summary = RunDir(out).read_summary()
    assert summary["label_source"] == "key 'label'" and summary["classes"] == ["10", "11"]
    assert 0.0 <= summary["final"]["accuracy"] <= 1.0


def test_pose_on_the_unit_authors_key_layout(pretrained: Path, tmp_path: Path) -> None:
    data = write_pose_store(tmp_path / "unit_pose", episodes=4, frames=8, unit_layout=True)
    out = tmp_path / "pose_unit_layout"
    r = train_tiny("pose", data, out, "--representation", pretrained, "--task", "3d", "--steps", "3")
    assert r.exit_code == 0, r.output
    cfg = RunDir(out).read_config()
    assert cfg["data"]["image_key"] == "tactile_left_image"
    assert RunDir(out).read_summary()["target_key"] == "6Dpose"  # its rotation part for the 3d task
