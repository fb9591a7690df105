"""Contact-only frames, the CPU preset and the verdict against the baseline (issue 8, phase 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from training_helpers import pose_frame, train_tiny, write_episodes

from training.config import (
    ClassifyConfig,
    ConfigError,
    PoseConfig,
    PretrainConfig,
    build_config,
)
from training.kinds import JOB_KINDS
from training.rundir import RunDir
from training.verdict import judge
from unit_collect.core import conventions as cv
from unit_collect.core.contact import detect_contact, detect_store_contact
from unit_collect.core.loader import LoaderError, TactileDataset
from unit_collect.core.store import EpisodeMeta, EpisodeStore

BLANK = (90, 110, 100)  # pose_frame's background (BGR)


def _store_with_lift_off(path: Path, episodes: int = 6, frames: int = 12) -> Path:
    """Bar frames between a blank first frame (the gel before the touch) and a blank last third
    (lift-off): contact False there, and their poses are far off."""
    rng = np.random.default_rng(3)

    def episode(e: int) -> tuple[dict[str, np.ndarray], EpisodeMeta]:
        yaw = rng.uniform(-1.2, 1.2, frames)
        contact = (np.arange(frames) >= 1) & (np.arange(frames) < 2 * frames // 3)
        quat = np.stack([np.zeros(frames), np.zeros(frames), np.sin(yaw / 2), np.cos(yaw / 2)], 1)
        images = np.stack([pose_frame(a, 0.0, 0.0, "bar") for a in yaw])
        images[~contact] = np.array(BLANK, np.uint8)  # the gel without the bar
        pose = np.concatenate([np.zeros((frames, 3)), quat], 1).astype(np.float32)
        arrays = {
            cv.TACTILE_KEY: images,
            cv.POSE6D_KEY: pose,
            cv.POSE3D_KEY: quat.astype(np.float32),
            cv.TIMESTAMP_KEY: 1.7e9 + e * 100 + np.arange(frames) / 10.0,
            cv.CONTACT_KEY: contact,
            cv.CONTACT_AREA_KEY: contact.astype(np.float32) * 20.0,
        }
        return arrays, EpisodeMeta(object="bar", sensor_serial="sim")

    return write_episodes(path, (episode(e) for e in range(episodes)), durable=False)


@pytest.fixture(scope="module")
def lift_off_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _store_with_lift_off(tmp_path_factory.mktemp("data") / "lift")


def test_loader_keeps_only_frames_where_the_flags_are_true(lift_off_store: Path) -> None:
    every = TactileDataset(lift_off_store, side="all", keys=[cv.POSE6D_KEY], image_hw=None)
    touching = TactileDataset(
        lift_off_store, side="all", keys=[cv.POSE6D_KEY], image_hw=None, require_true=[cv.CONTACT_KEY]
    )
    assert len(every) == 72 and len(touching) == 42
    frames = np.concatenate([touching.frame_indices(i) for i in range(len(touching))])
    assert ((frames % 12 >= 1) & (frames % 12 < 8)).all()  # never a frame without contact
    windows = TactileDataset(
        lift_off_store, side="all", keys=[cv.POSE6D_KEY], horizon=4, require_true=[cv.CONTACT_KEY]
    )
    assert len(windows) == 6 * 4  # windows inside the 7 contact frames of each episode
    with pytest.raises(LoaderError, match="not one bool"):
        TactileDataset(lift_off_store, side="all", require_true=[cv.CONTACT_AREA_KEY])
    with pytest.raises(LoaderError, match="not in the store"):
        TactileDataset(lift_off_store, side="all", require_true=["touching"])


def test_pose_trains_on_contact_frames_by_default_and_says_so(
    pretrained: Path, lift_off_store: Path, tmp_path: Path
) -> None:
    out = tmp_path / "pose"
    r = train_tiny("pose", lift_off_store, out, "--representation", pretrained, "--set", "trainer.epochs=2")
    assert r.exit_code == 0, r.output
    summary = RunDir(out).read_summary()
    assert summary["frames"]["contact_only"] is True and "interpolated" in summary["frames"]["reason"]
    split = summary["split"]
    assert split["train_frames"] == 7 * split["train_episodes"]
    assert split["eval_frames"] == 7 * split["eval_episodes"]
    # The verdict: baseline beside the metric, a flag, and the console's words.
    assert set(summary["baseline"]) >= {"rot_mae_rad"}
    verdict = summary["verdict"]
    assert isinstance(verdict["better_than_baseline"], bool) and verdict["text"]
    assert verdict["metrics"]["rot_mae_rad"]["baseline"] == summary["baseline"]["rot_mae_rad"]
    assert (
        f"verdict ({'better than baseline' if verdict['better_than_baseline'] else 'NO BETTER'}" in r.output
    )
    every = tmp_path / "every"
    r = train_tiny(
        "pose", lift_off_store, every, "--representation", pretrained, "--set", "trainer.epochs=1",
        "--set", "data.contact_only=false",
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert RunDir(every).read_summary()["split"]["train_frames"] == 12 * split["train_episodes"]


def test_contact_detector_against_the_first_frame(lift_off_store: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    blank = np.full((240, 320, 3), BLANK, np.uint8)
    noisy = np.clip(blank + rng.integers(-3, 4, (4, 240, 320, 3)), 0, 255).astype(np.uint8)
    pressed = noisy.copy()
    pressed[0, 100:105, 100:106] += 20  # 30 pixels: contact
    pressed[1, 100:102, 100:105] += 20  # 10 pixels: below min_pixels
    assert detect_contact(pressed, blank).tolist() == [True, False, False, False]
    small = pressed[:, ::2, ::2]  # 120x160: min_pixels scales to 5
    assert detect_contact(small, blank[::2, ::2]).tolist() == [True, False, False, False]
    with pytest.raises(ValueError, match="differ in shape"):
        detect_contact(pressed, blank[:10])
    truth = np.asarray(EpisodeStore.open(lift_off_store).read_range(cv.CONTACT_KEY, 0, 72), dtype=bool)
    assert (detect_store_contact(lift_off_store) == truth).all()


def test_contact_only_on_a_store_without_the_key_uses_the_detector(
    pretrained: Path, lift_off_store: Path, tmp_path: Path
) -> None:
    # The same frames without the contact key: the detector finds the same 7 frames per episode.
    src = EpisodeStore.open(lift_off_store)
    keys = [cv.TACTILE_KEY, cv.POSE6D_KEY, cv.POSE3D_KEY, cv.TIMESTAMP_KEY]
    episodes = []
    for ep in range(src.n_episodes):
        rows = src.episode_range(ep)
        episodes.append(
            ({k: np.asarray(src.read_range(k, rows.start, rows.stop)) for k in keys}, src.episode_meta(ep))
        )
    plain = write_episodes(tmp_path / "plain", episodes, durable=False)
    out = tmp_path / "detected"
    r = train_tiny("pose", plain, out, "--representation", pretrained, "--set", "trainer.epochs=1",
                   "--set", "data.contact_only=true")  # fmt: skip
    assert r.exit_code == 0, r.output
    summary = RunDir(out).read_summary()
    assert summary["frames"]["source"] == "detector" and summary["frames"]["detector"]["frames"] == 42
    assert summary["split"]["train_frames"] == 7 * summary["split"]["train_episodes"]
    default = tmp_path / "default"
    r = train_tiny("pose", plain, default, "--representation", pretrained, "--set", "trainer.epochs=1")
    assert r.exit_code == 0, r.output
    assert RunDir(default).read_summary()["frames"]["contact_only"] is False  # no key: every frame, said


def test_positions_predicted_in_mm_are_scored_in_mm(pretrained: Path, pose_store: Path, tmp_path) -> None:
    baselines = []
    for unit in ("m", "mm"):
        out = tmp_path / unit
        r = train_tiny("pose", pose_store, out, "--representation", pretrained, "--task", "6d",
                       "--set", "trainer.epochs=1", "--set", f"position_unit={unit}")  # fmt: skip
        assert r.exit_code == 0, r.output
        summary = RunDir(out).read_summary()
        assert summary["units"]["predicted_position"] == unit
        assert 0.3 < summary["final"]["pos_mae_mm"] < 30  # mm either way, not metres nor micrometres
        baselines.append(summary["baseline"])
    assert baselines[0] == pytest.approx(baselines[1], rel=1e-5)


def test_cpu_preset_keeps_the_papers_latent_and_starts_without_a_gan() -> None:
    cfg = build_config(PretrainConfig, preset="cpu", flags={"data": {"dataset": "x"}})
    assert cfg.model.latent_shape == (3, 16, 20) and tuple(cfg.model.image_size) == (32, 40)
    assert cfg.model.ch == 16 and cfg.model.ch_mult == [1, 1] and cfg.model.num_res_blocks == 1
    assert cfg.disc.enabled is False
    assert cfg.optim.base_lr * cfg.trainer.batch_size == pytest.approx(8e-4) and cfg.trainer.batch_size == 8
    tiny = build_config(PretrainConfig, preset="tiny", flags={"data": {"dataset": "x"}})
    assert tiny.model.latent_shape == (3, 16, 20) and tiny.disc.disc_start == 50  # the tests' preset stays
    pose = build_config(PoseConfig, preset="cpu", presets=dict(JOB_KINDS["pose"].presets), flags={
        "data": {"dataset": "x"}, "representation": "r"})  # fmt: skip
    assert pose.position_unit == "mm" and pose.position_weight == 1.0
    assert pose.head.channels == [16, 32] and pose.trainer.epochs == 10
    classify = build_config(ClassifyConfig, preset="cpu", presets=dict(JOB_KINDS["classify"].presets), flags={
        "data": {"dataset": "x"}, "representation": "r"})  # fmt: skip
    assert classify.head.channels == [16, 32]
    with pytest.raises(ConfigError, match="unknown preset"):
        build_config(PretrainConfig, preset="gpu", flags={"data": {"dataset": "x"}})


def test_verdict_needs_a_margin_on_every_headline_metric() -> None:
    good = judge(
        {"rot_mae_rad": 0.2, "pos_mae_mm": 0.4},
        {"rot_mae_rad": 0.7, "pos_mae_mm": 0.8},
        ["rot_mae_rad", "pos_mae_mm"],
    )
    assert good.better_than_baseline and good.text.startswith("better than the constant baseline by 50%")
    assert good.metrics["rot_mae_rad"].better_by == pytest.approx(5 / 7)
    mixed = judge(
        {"rot_mae_rad": 0.2, "pos_mae_mm": 0.79},
        {"rot_mae_rad": 0.7, "pos_mae_mm": 0.8},
        ["rot_mae_rad", "pos_mae_mm"],
    )
    assert (
        not mixed.better_than_baseline and "no better than a constant predictor on pos_mae_mm" in mixed.text
    )
    assert "better on rot_mae_rad" in mixed.text
    acc = judge(
        {"accuracy": 0.9},
        {"accuracy": 0.5},
        ["accuracy"],
        modes={"accuracy": "max"},
        baseline_name="majority-class",
    )
    assert acc.better_than_baseline and acc.metrics["accuracy"].better_by == pytest.approx(0.8)
    worse = judge({"accuracy": 0.5}, {"accuracy": 0.5}, ["accuracy"], modes={"accuracy": "max"})
    assert not worse.better_than_baseline
    assert not judge({}, {"rot_mae_rad": 1.0}, ["rot_mae_rad"]).better_than_baseline
