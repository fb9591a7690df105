"""Configs (presets, files, overrides, schema), describe, and the errors a user can run into."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from training_helpers import metrics_of, run_cli, train_tiny, write_episodes

from training.config import (
    ConfigError,
    PoseConfig,
    PretrainConfig,
    build_config,
)
from training.kinds import config_schemas
from training.losses import LPIPSWeightsError, load_lpips, ssim
from training.rundir import RunDir
from training.trainer import ResumableBatchSampler
from unit_collect.core.store import EpisodeMeta


def test_describe_paper_matches_the_reference_counts() -> None:
    r = run_cli("train", "describe", "--preset", "paper", "--json")
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    p = info["parameters"]
    for name, millions in (("encoder", 25.18), ("decoder", 37.15), ("discriminator", 2.77)):
        assert abs(p[name] / 1e6 - millions) / millions < 0.005, (name, p[name])
    assert abs(p["autoencoder"] / 1e6 - 62.33) < 0.01
    assert p["quantizer"] == 1024 * 3
    assert info["latent_shape"] == [3, 16, 20] and info["input_shape"] == [3, 128, 160]
    assert abs(p["pose_head_3d"] / 1e6 - 2.08) < 0.01
    no_vq = json.loads(run_cli("train", "describe", "--no-vq", "--json").output)
    assert no_vq["parameters"]["quantizer"] == 0 and no_vq["parameters"]["encoder"] < p["encoder"]
    # tiny's pose head is the tiny pose job's (channels [16, 32], MLP [32]: ~26 k), not the paper's.
    tiny = json.loads(run_cli("train", "describe", "--preset", "tiny", "--json").output)
    assert 20_000 < tiny["parameters"]["pose_head_3d"] < 40_000


def test_every_config_field_has_a_description() -> None:
    def walk(schema: dict, defs: dict, where: str) -> None:
        for name, prop in schema.get("properties", {}).items():
            if name == "job":
                continue
            ref = prop.get("$ref") or next((a["$ref"] for a in prop.get("anyOf", []) if "$ref" in a), None)
            if ref:
                walk(defs[ref.split("/")[-1]], defs, f"{where}.{name}")
            else:
                assert prop.get("description"), f"{where}.{name} has no description"

    for job, schema in config_schemas().items():
        walk(schema, schema.get("$defs", {}), job)


def test_preset_file_flags_and_overrides_resolve_in_order(tmp_path: Path) -> None:
    yaml_file = tmp_path / "c.yaml"
    yaml_file.write_text("model:\n  ch: 64\ntrainer:\n  batch_size: 7\n  steps: 5\n")
    cfg = build_config(
        PretrainConfig,
        preset="tiny",
        file=yaml_file,
        flags={"data": {"dataset": "d"}, "trainer": {"steps": 9}},
        overrides=["model.n_embed=32", "trainer.seed=3", "model.ch_mult=[1, 2]"],
    )
    assert cfg.model.ch == 64 and cfg.trainer.batch_size == 7 and cfg.trainer.steps == 9
    assert cfg.model.n_embed == 32 and cfg.trainer.seed == 3 and cfg.model.ch_mult == [1, 2]
    assert cfg.model.norm_groups == 8  # from the tiny preset
    json_file = tmp_path / "c.json"
    json_file.write_text(json.dumps({"trainer": {"epochs": 2}}))
    cfg = build_config(PretrainConfig, preset="paper", file=json_file, flags={"data": {"dataset": "d"}})
    assert cfg.trainer.epochs == 2 and cfg.model.ch == 128
    with pytest.raises(ConfigError, match=r"model\.ch"):
        build_config(PretrainConfig, flags={"data": {"dataset": "d"}}, overrides=["model.ch=abc"])
    with pytest.raises(ConfigError, match=r"section\.field=value"):
        build_config(PretrainConfig, flags={"data": {"dataset": "d"}}, overrides=["nonsense"])
    with pytest.raises(ConfigError, match="Extra inputs"):
        build_config(PretrainConfig, flags={"data": {"dataset": "d"}}, overrides=["model.chh=3"])
    with pytest.raises(ConfigError, match="representation"):
        build_config(PoseConfig, flags={"data": {"dataset": "d"}})


def test_bad_store_error_lists_the_keys_present(tmp_path: Path) -> None:
    arrays = {"tactile_image": np.zeros((3, 240, 320, 3), np.uint8), "timestamp": np.arange(3) / 10 + 1.7e9}
    nopose = write_episodes(tmp_path / "nopose", [(arrays, EpisodeMeta(object="x"))])
    r = train_tiny("pose", nopose, tmp_path / "run", "--backbone", "cnn-scratch", "--task", "6d")
    assert r.exit_code == 2
    assert "6Dpose" in r.output and "tactile_image, timestamp" in r.output
    r = train_tiny("pretrain", nopose, tmp_path / "run2", "--set", "data.image_key=gel")
    assert r.exit_code == 2 and "gel" in r.output and "tactile_image" in r.output
    assert not RunDir(tmp_path / "run2").path.exists()  # inputs are checked before the run dir is made


def test_lpips_asked_for_and_missing_names_the_path(tmp_path: Path, pose_store: Path) -> None:
    missing = tmp_path / "weights" / "vgg_lpips.pth"
    r = train_tiny("pretrain", pose_store, tmp_path / "run", "--lpips", missing)
    assert r.exit_code == 2 and str(missing) in r.output
    partial = tmp_path / "partial.pth"
    torch.save({"lin0.model.1.weight": torch.zeros(1, 64, 1, 1)}, partial)
    with pytest.raises(LPIPSWeightsError, match="incomplete"):
        load_lpips(partial)


def test_ssim_is_one_for_identical_images_and_lower_otherwise() -> None:
    x = torch.rand(2, 3, 32, 40)
    assert ssim(x, x).item() == pytest.approx(1.0, abs=1e-5)
    assert ssim(x, torch.rand(2, 3, 32, 40)).item() < 0.5


def test_resumable_sampler_resumes_mid_epoch_and_shards() -> None:
    s = ResumableBatchSampler(range(10), 3, seed=5)
    s.set_position(2)
    full = list(s)
    s.set_position(2, start_batch=2)
    assert list(s) == full[2:]
    shards = [list(ResumableBatchSampler(range(10), 3, seed=5, rank=r, world_size=2)) for r in (0, 1)]
    flat = sorted(i for shard in shards for batch in shard for i in batch)
    assert len(flat) == 10 and set(flat) == set(range(10))


def test_bench_train_runs_on_the_tiny_preset() -> None:
    r = run_cli("bench", "train", "--preset", "tiny", "--steps", "1", "--no-loader", "--json")
    assert r.exit_code == 0, r.output
    rows = json.loads(r.output)["rows"]
    assert {row["what"] for row in rows} == {"pretrain", "pose_head", "pose_head_cached"}
    assert all(row["images_per_s"] > 0 for row in rows)


def test_lpips_loads_torchvision_and_lpips_files_from_a_directory(tmp_path: Path, pose_store: Path) -> None:
    from training.losses import LPIPS

    weights = tmp_path / "lpips"
    weights.mkdir()
    state = LPIPS().state_dict()
    torch.manual_seed(0)
    vgg = {k: torch.randn_like(v) * 0.05 for k, v in state.items() if k.startswith("features.")}
    lins = {
        f"lin{k[5]}.model.1.weight": torch.rand_like(v) for k, v in state.items() if k.startswith("lins.")
    }
    torch.save(vgg, weights / "vgg16-397923af.pth")  # torchvision naming
    torch.save(lins, weights / "vgg.pth")  # lpips naming
    lp = load_lpips(weights)
    x, y = torch.rand(2, 3, 32, 40), torch.rand(2, 3, 32, 40)
    assert torch.allclose(lp(x, x), torch.zeros(2), atol=1e-6) and (lp(x, y) > 0).all()
    out = tmp_path / "run"
    r = train_tiny(
        "pretrain", pose_store, out, "--steps", "2", "--lpips", weights, "--set", "trainer.log_every=1"
    )
    assert r.exit_code == 0, r.output
    assert all("lpips" in m for m in metrics_of(out))
