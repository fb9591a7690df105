"""Helpers of the training tests: small real episode stores whose images encode the object pose, and the
`unit-collect train ...` commands run in this process."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
from click.testing import Result
from typer.testing import CliRunner

from training.rundir import RunDir
from unit_collect.app.cli import app
from unit_collect.core import conventions as cv
from unit_collect.core.store import EpisodeMeta, EpisodeStore

_RUNNER = CliRunner()


def run_cli(*args: str | Path) -> Result:
    """``unit-collect ARGS`` in this process (typer's CliRunner); paths are passed as strings."""
    return _RUNNER.invoke(app, [str(a) for a in args])


def train_tiny(command: str, dataset: Path, out: Path, *args: str | Path) -> Result:
    """``unit-collect train COMMAND DATASET --out OUT --preset tiny ARGS``."""
    return run_cli("train", command, dataset, "--out", out, "--preset", "tiny", *args)


def metrics_of(run: Path, kind: str = "train") -> list[dict]:
    """The metrics.jsonl lines of run directory ``run`` of one kind (train or eval)."""
    return [m for m in RunDir(run).read_metrics() if m["kind"] == kind]


def write_episodes(
    path: Path, episodes: Iterable[tuple[dict[str, np.ndarray], EpisodeMeta]], *, durable: bool = True
) -> Path:
    """A new store at ``path`` holding ``episodes`` (arrays, metadata), closed again; returns ``path``.

    ``durable=False`` skips the os.sync per episode (test data that need not survive a power cut).
    """
    store = EpisodeStore.create(path, durable=durable)
    try:
        for arrays, meta in episodes:
            store.add_episode(arrays, meta)
    finally:
        store.close()
    return path


MM_PER_PX = 0.0625  # GelSight Mini at 320x240


def pose_frame(yaw: float, x_m: float, y_m: float, shape: str) -> np.ndarray:
    """A 240x320 BGR tactile-like frame: a bright bar (or disc) rotated by ``yaw``, shifted by (x, y)."""
    img = np.full(cv.TACTILE_SHAPE, (90, 110, 100), dtype=np.uint8)
    cx = round(160 + x_m * 1000 / MM_PER_PX)
    cy = round(120 + y_m * 1000 / MM_PER_PX)
    if shape == "bar":
        cv2.ellipse(img, (cx, cy), (90, 14), float(np.degrees(yaw)), 0, 360, (200, 230, 160), -1)
    else:
        cv2.circle(img, (cx, cy), 40, (160, 200, 230), -1)
    return cv2.GaussianBlur(img, (0, 0), 2)


def write_pose_store(
    path: Path,
    *,
    episodes: int = 6,
    frames: int = 16,
    objects: tuple[str, ...] = ("bar",),
    seed: int = 0,
    label_key: bool = False,
    unit_layout: bool = False,
) -> Path:
    """A store of ``episodes`` x ``frames`` frames with 3Dpose/6Dpose (yaw about z, xyzw, metres).

    The yaw of each frame is drawn in (-75, 75) degrees (the bar is symmetric under 180 degrees); the
    images follow the pose, so a head can learn it. Episode ``i`` shows ``objects[i % len(objects)]``;
    with ``label_key`` each frame also stores that object's index under ``label`` (int64); with
    ``unit_layout`` the keys are those of UniT's pose data (``tactile_left_image`` + ``6Dpose`` only).
    """
    rng = np.random.default_rng(seed)

    def episode(e: int) -> tuple[dict[str, np.ndarray], EpisodeMeta]:
        obj = objects[e % len(objects)]
        yaw = rng.uniform(-np.radians(75), np.radians(75), frames)
        xy = rng.uniform(-0.003, 0.003, (frames, 2))
        quat = np.stack([np.zeros(frames), np.zeros(frames), np.sin(yaw / 2), np.cos(yaw / 2)], 1)
        pose6 = np.concatenate([xy, np.zeros((frames, 1)), quat], 1).astype(np.float32)
        images = np.stack([pose_frame(a, x, y, obj) for a, (x, y) in zip(yaw, xy, strict=True)])
        arrays = {
            cv.TACTILE_KEY: images,
            cv.POSE6D_KEY: pose6,
            cv.POSE3D_KEY: quat.astype(np.float32),
            cv.TIMESTAMP_KEY: 1.7e9 + e * 100 + np.arange(frames) / cv.DEFAULT_RATE_HZ,
        }
        if unit_layout:
            arrays = {"tactile_left_image": images, cv.POSE6D_KEY: pose6}
        if label_key:
            arrays[cv.LABEL_KEY] = np.full(frames, 10 + objects.index(obj), dtype=np.int64)
        return arrays, EpisodeMeta(object=obj, sensor_serial="sim")

    return write_episodes(path, (episode(e) for e in range(episodes)))
