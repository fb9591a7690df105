"""Fixtures of the training tests (stores from :mod:`training_helpers`, one thread per test process)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from training_helpers import write_pose_store


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    # One thread: on a loaded 2-core machine two intra-op threads make these tiny models ~5x slower.
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def pose_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 episodes x 24 frames of the bar object."""
    return write_pose_store(tmp_path_factory.mktemp("data") / "bar", episodes=8, frames=24)


@pytest.fixture(scope="session")
def mixed_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 episodes alternating two objects (bar, disc), for classification and other-object grids."""
    return write_pose_store(
        tmp_path_factory.mktemp("data") / "mixed", episodes=6, frames=12, objects=("bar", "disc")
    )


@pytest.fixture(scope="session")
def pretrained(pose_store: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny pretraining run (100 steps, GAN from 50) on ``pose_store``: the representation of the head
    tests."""
    from training.config import PretrainConfig, build_config
    from training.pretrain import run_pretrain

    out = tmp_path_factory.mktemp("runs") / "pretrain"
    cfg = build_config(
        PretrainConfig,
        preset="tiny",
        flags={"data": {"dataset": str(pose_store)}},
        overrides=["image_every=100", "trainer.steps=100"],
    )
    run_pretrain(cfg, out)
    return out
