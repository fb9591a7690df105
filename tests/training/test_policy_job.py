"""The `train policy` job end to end on real stores (UniT policy layout and ours), key discovery, the bad
store error, and the frozen encoder staying frozen."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from training_helpers import metrics_of, write_episodes

from training.config import PretrainConfig, build_config
from training.data import DataError, resolve_split
from training.policy.config import POLICY_PRESETS, PolicyConfig, PolicyDataConfig
from training.policy.data import PolicyDataError, discover_keys
from training.policy.job import PolicyJob, train_policy
from training.policy.runner import PolicyRunner
from training.pretrain import run_pretrain
from training.rundir import RunDir
from training.trainer import setup_runtime
from unit_collect.core.store import EpisodeMeta, EpisodeStore

N_EPISODES, N_FRAMES = 6, 32


def _tactile_frames(rng: np.random.Generator, n: int) -> np.ndarray:
    """240x320 BGR frames of a gel with one soft contact, plus sensor noise (compressible, cheap to write)."""
    yy, xx = np.mgrid[0:240, 0:320]
    blob = 100 + 120 * np.exp(-((yy - 120) ** 2 + (xx - 160) ** 2) / 800.0)
    frames = np.repeat(blob[None, :, :, None], n, axis=0) + rng.integers(0, 4, (n, 240, 320, 1))
    return np.repeat(frames, 3, axis=3).astype(np.uint8)


DECAY = 0.93  # per frame
JOINT_GAIN = np.linspace(-1.5, 1.5, 14)  # coupled joints: one random start per episode, scaled per joint


def _trajectory(rng: np.random.Generator, n: int, dim: int = 14) -> np.ndarray:
    """Joint trajectories ``(n + 1, dim)`` settling from a random start: ``q[t + 1] = DECAY * q[t]``, so
    the current frame determines every future one (a relation the policy can learn)."""
    start = rng.uniform(0.3, 1.0) * JOINT_GAIN[:dim]
    return (start * DECAY ** np.arange(n + 1)[:, None]).astype(np.float32)


@pytest.fixture(scope="module")
def unit_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store in the UniT authors' policy layout: action[t] = qpos[t + 1] (a learnable relation)."""
    rng = np.random.default_rng(0)

    def episode() -> tuple[dict[str, np.ndarray], EpisodeMeta]:
        traj = _trajectory(rng, N_FRAMES, 14)
        arrays = {
            "tactile_left_image": _tactile_frames(rng, N_FRAMES),
            "cam_high": np.full((N_FRAMES, 64, 64, 3), 90, np.uint8)
            + rng.integers(0, 8, (N_FRAMES, 64, 64, 3), dtype=np.uint8),
            "qpos": traj[:-1],
            "action": traj[1:],
        }
        return arrays, EpisodeMeta(object="legs")

    path = tmp_path_factory.mktemp("policy") / "aloha"
    return write_episodes(path, (episode() for _ in range(N_EPISODES)), durable=False)


@pytest.fixture(scope="module")
def our_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One of our recording stores: tactile_image + 6Dpose + timestamp, no action key."""
    rng = np.random.default_rng(1)

    def episode(e: int) -> tuple[dict[str, np.ndarray], EpisodeMeta]:
        pose = np.zeros((N_FRAMES, 7), dtype=np.float32)
        pose[:, :3] = _trajectory(rng, N_FRAMES, 3)[:-1] * 0.01
        pose[:, 6] = 1.0
        arrays = {
            "tactile_image": _tactile_frames(rng, N_FRAMES),
            "6Dpose": pose,
            "timestamp": 1.7e9 + e * 100 + np.arange(N_FRAMES) / 10.0,
        }
        return arrays, EpisodeMeta(object="allen_key")

    path = tmp_path_factory.mktemp("policy") / "ours"
    return write_episodes(path, (episode(e) for e in range(4)), durable=False)


@pytest.fixture(scope="module")
def representation(tmp_path_factory: pytest.TempPathFactory, unit_store: Path) -> Path:
    """A pretraining run directory from the real `train pretrain` job (tiny preset, a few steps)."""
    cfg = build_config(
        PretrainConfig,
        preset="tiny",
        flags={
            "data": {"dataset": str(unit_store), "image_key": "tactile_left_image"},
            "trainer": {"steps": 2},
        },
    )
    out = tmp_path_factory.mktemp("rep") / "pretrain_run"
    run_pretrain(cfg, out)
    return out


def _config(dataset: Path, representation: Path, **flags: object) -> PolicyConfig:
    data = {"data": {"dataset": str(dataset)}, "representation": str(representation)}
    trainer = {"threads": 1, **flags.pop("trainer", {})}  # one thread: tiny ops on a shared 2-core machine
    return build_config(
        PolicyConfig, preset="tiny", presets=POLICY_PRESETS, flags={**data, **flags, "trainer": trainer}
    )


def test_tiny_policy_on_the_unit_layout_beats_constant_predictors(
    unit_store: Path, representation: Path, tmp_path: Path
) -> None:
    cfg = _config(unit_store, representation, trainer={"steps": 40})
    summary = train_policy(cfg, tmp_path / "run")

    run = RunDir(tmp_path / "run")
    assert json.loads(run.config_path.read_text())["job"] == "policy"
    assert run.read_progress().state == "done"
    assert run.read_summary() == json.loads(json.dumps(summary))
    metrics = run.read_metrics()
    assert any(m["kind"] == "train" and "loss" in m for m in metrics)
    evals = [m for m in metrics if m["kind"] == "eval"]
    assert evals and evals[-1]["step"] == 40
    assert run.latest_checkpoint.is_file() and run.best_checkpoint.is_file()
    assert summary["keys"]["tactile"] == ["tactile_left_image"]
    assert summary["keys"]["camera"] == ["cam_high"]
    assert summary["keys"]["lowdim"] == ["qpos"]
    final = summary["final"]
    # Held-out episodes: the learnt policy must clearly beat predicting zeros or the training mean.
    assert final["action_mse"] < 0.25 * final["baseline_mean_mse"], final
    assert final["action_mse"] < 0.25 * final["baseline_zero_mse"], final
    # The training loss fell.
    losses = [m["loss"] for m in metrics if m["kind"] == "train"]
    assert np.mean(losses[-3:]) < 0.6 * losses[0]

    # The saved policy runs on raw observations of a held-out episode, as a rollout would.
    runner = PolicyRunner.load(tmp_path / "run")
    held_out = resolve_split(unit_store, val_ratio=cfg.split.val_ratio, seed=cfg.split.seed).split.val[0]
    with EpisodeStore.open(unit_store) as store:
        frames = store.episode_slice(held_out)
        obs = {k: store.read_range(k, frames.start + 4, frames.start + 6) for k in runner.keys.lowdim}
        obs |= {
            k: store.read_range(k, frames.start + 4, frames.start + 6)
            for k in ("tactile_left_image", "cam_high")
        }
        true = store.read_range("action", frames.start + 5, frames.start + 13)
    executed = runner.executed(runner.predict(obs))
    assert executed.shape == (8, 14)
    assert np.mean((executed - true) ** 2) < 0.25 * np.mean(true**2)
    with pytest.raises(ValueError, match=r"qpos: expected \(2, 14\) values .* got \(2, 5\)"):
        runner.predict({**obs, "qpos": obs["qpos"][:, :5]})


def test_our_store_derives_actions_from_the_next_pose(
    our_store: Path, representation: Path, tmp_path: Path
) -> None:
    cfg = _config(our_store, representation, trainer={"steps": 6, "log_every": 3})
    summary = train_policy(cfg, tmp_path / "run")
    assert summary["keys"] == {
        "tactile": ["tactile_image"],
        "camera": [],
        "lowdim": ["6Dpose"],
        "action": "6Dpose",
        "action_from": "6Dpose",
    }
    assert np.isfinite(summary["final"]["action_mse"])


def test_store_without_actions_lists_the_keys_present(tmp_path: Path, representation: Path) -> None:
    store = EpisodeStore.create(tmp_path / "bad", durable=False)
    rng = np.random.default_rng(2)
    store.add_episode(
        {"tactile_left_image": _tactile_frames(rng, 20), "qpos": np.zeros((20, 14), np.float32)}
    )
    store.close()
    cfg = _config(tmp_path / "bad", representation)
    with pytest.raises(PolicyDataError, match=r"no action key 'action'.*qpos.*tactile_left_image"):
        train_policy(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()  # checked before the run directory is made


def test_windows_and_split_are_checked_before_the_run_dir_exists(
    our_store: Path, representation: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    # Episodes of 32 frames cannot hold a 128-frame window.
    cfg = _config(our_store, representation, model={"horizon": 128})
    with pytest.raises(PolicyDataError, match=r"model.horizon 128"):
        train_policy(cfg, out)
    assert not out.exists()
    cfg = _config(our_store, representation, split={"val_ratio": 0.0})
    with pytest.raises(DataError, match="no val episode to evaluate on"):
        train_policy(cfg, out)
    assert not out.exists()


def test_key_discovery_rules() -> None:
    keys = {
        "tactile_left_image": ((240, 320, 3), "uint8"),
        "tactile_right_image": ((240, 320, 3), "uint8"),
        "cam_low": ((480, 640, 3), "uint8"),
        "cam_high": ((480, 640, 3), "uint8"),
        "qpos": ((14,), "float32"),
        "action": ((14,), "float32"),
    }
    found = discover_keys(keys, PolicyDataConfig(dataset=Path(".")))
    assert found.tactile == ["tactile_left_image", "tactile_right_image"]
    assert found.camera == ["cam_high", "cam_low"]
    assert (found.lowdim, found.action, found.action_from) == (["qpos"], "action", None)
    with pytest.raises(PolicyDataError, match=r"camera keys .*'cam_side'.* keys present: action"):
        discover_keys(keys, PolicyDataConfig(dataset=Path("."), camera_keys=["cam_side"]))
    no_fallback = PolicyDataConfig(dataset=Path("."), action_key="act", action_fallback=None)
    with pytest.raises(PolicyDataError, match="no action key 'act'"):
        discover_keys(keys, no_fallback)
    with pytest.raises(PolicyDataError, match=r"keys \['qpos'\] do not hold \(H, W, 3\) uint8 images"):
        discover_keys(keys, PolicyDataConfig(dataset=Path("."), tactile_keys=["qpos"]))


def test_the_encoder_stays_frozen_while_the_policy_trains(
    unit_store: Path, representation: Path, tmp_path: Path
) -> None:
    # Without the latent cache the encoder runs inside every training step: the strongest check.
    cfg = _config(unit_store, representation, cache_latents=False, trainer={"steps": 3})
    run = RunDir(tmp_path / "run")
    run.prepare(resume=False)
    job = PolicyJob(cfg, run, setup_runtime(cfg.trainer))
    job.lr_schedule = torch.optim.lr_scheduler.LambdaLR(job.optimizer, lambda _: 1.0)
    encoder = job.tactile_encoder
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    trainable_before = {k: v.clone() for k, v in job.net.state_dict().items()}
    batch = torch.utils.data.default_collate([job.train_set[i] for i in range(8)])
    assert batch["obs"]["tactile_left_image"].dtype == torch.uint8  # raw frames, encoded in the step
    for step in range(3):
        job.step(batch, step)
    assert not encoder.training and not encoder.encoder.training
    assert all(not p.requires_grad and p.grad is None for p in encoder.parameters())
    assert all(torch.equal(before[k], v) for k, v in encoder.state_dict().items())
    # ... while the policy itself did train, and none of its parameters belong to the encoder.
    assert any(not torch.equal(trainable_before[k], v) for k, v in job.net.state_dict().items())
    encoder_ids = {id(p) for p in encoder.parameters()}
    assert not encoder_ids & {id(p) for p in job.net.parameters()}
    assert not any(k.startswith("encoder.") for k in job.state()["model"])


def test_runs_are_deterministic_and_resume_continues_from_the_latest_checkpoint(
    our_store: Path, representation: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    cfg = _config(our_store, representation, trainer={"steps": 4, "log_every": 2})
    train_policy(cfg, out)
    first = torch.load(RunDir(out).latest_checkpoint, weights_only=False)
    assert first["step"] == 4
    # Same seed, same config: bit-identical weights (deterministic on CPU).
    train_policy(cfg, tmp_path / "again")
    again = torch.load(RunDir(tmp_path / "again").latest_checkpoint, weights_only=False)
    assert all(torch.equal(v, again["model"][k]) for k, v in first["model"].items())
    longer = build_config(PolicyConfig, base=RunDir(out).read_config(), flags={"trainer": {"steps": 8}})
    summary = train_policy(longer, out, resume=True)
    assert summary["steps"] == 8
    steps = [m["step"] for m in metrics_of(out)]
    assert steps == [2, 4, 6, 8]
    with pytest.raises(Exception, match="already holds a run"):
        train_policy(longer, out)


def test_the_cli_trains_a_tiny_policy(our_store: Path, representation: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli_run"
    cmd = [
        str(Path(sys.executable).with_name("unit-collect")), "train", "policy", str(our_store),
        "--representation", str(representation), "--out", str(out), "--tiny", "--steps", "2",
        "--set", "trainer.threads=1",
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    headline = json.loads(done.stdout.strip().splitlines()[-1])
    assert headline["steps"] == 2 and "action_mse" in headline
    assert RunDir(out).read_summary()["keys"]["action_from"] == "6Dpose"


def test_every_policy_config_field_is_described_for_the_dashboard() -> None:
    schema = PolicyConfig.model_json_schema()
    sections = [schema, *schema["$defs"].values()]
    ours = [s for s in sections if s.get("title", "").startswith(("Policy", "DDIM", "EMA"))]
    assert len(ours) >= 5
    undocumented = [
        f"{s['title']}.{name}"
        for s in ours
        for name, prop in s.get("properties", {}).items()
        if not prop.get("description")
    ]
    assert not undocumented
