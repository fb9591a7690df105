"""`unit-collect train pose`: 3D (rotation) or 6D (position + rotation) pose from tactile frames.

Targets follow unit_collect.core.conventions: quaternions ``(qx, qy, qz, qw)``, positions in metres.
3d reads ``3Dpose`` (N, 4) (or the rotation part of ``6Dpose`` when the store has no ``3Dpose``); 6d
reads ``6Dpose`` (N, 7). The head predicts 4 (3d) or 7 (6d) numbers; predicted quaternions are
normalised before scoring.

Loss: ``2 arccos |<q_hat, q>|`` (dot clamped to 1 - 1e-7; |.| because q and -q are one rotation), plus
``position_weight`` (1000) x MSE of the position in ``position_unit`` (metres; ``mm`` for the cpu preset)
for 6d. Metrics on the held-out episodes:
``rot_mae_rad`` (mean angle error), and for 6d ``pos_mae_mm_{x,y,z}`` (per-axis mean absolute error, the
reference's position metric), ``pos_mae_mm`` (their mean) and ``pos_euclid_mm`` (mean Euclidean error).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from training.config import PoseConfig
from training.data import (
    DataError,
    default_pose_key,
    key_specs,
    require_image_key,
    require_keys,
    resolve_image_key,
)
from training.head_job import HeadTask, run_head_job
from unit_collect.core import conventions as cv
from unit_collect.core.geometry import quat_angle, quat_normalize

log = logging.getLogger(__name__)


def quaternion_angle_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean ``2 arccos |<normalise(pred), normalise(target)>|`` over the batch (radians)."""
    dot = (F.normalize(pred, dim=-1) * F.normalize(target, dim=-1)).sum(-1).abs()
    return (2.0 * torch.acos(dot.clamp(max=1.0 - 1e-7))).mean()


def pose_metrics(pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """Rotation MAE (rad) and, for 7-vectors, position errors in mm (per-axis MAE and Euclidean)."""
    p, t = pred.double().numpy(), target.double().numpy()
    out = {"rot_mae_rad": float(quat_angle(p[:, -4:], t[:, -4:]).mean())}
    if p.shape[1] == cv.POSE6D_DIM:
        err_mm = np.abs(p[:, :3] - t[:, :3]) * 1000.0
        for axis, e in zip("xyz", err_mm.T, strict=True):
            out[f"pos_mae_mm_{axis}"] = float(e.mean())
        out["pos_mae_mm"] = float(err_mm.mean())
        out["pos_euclid_mm"] = float(np.linalg.norm(err_mm, axis=1).mean())
    return out


def constant_baseline(train: torch.Tensor, test: torch.Tensor) -> dict[str, float]:
    """Metrics of predicting one constant pose for every test frame: the training set's mean rotation
    (principal eigenvector of sum q q^T, sign-invariant) and mean position."""
    t = train.double().numpy()
    q = quat_normalize(t[:, -4:])
    mean_q = np.linalg.eigh(q.T @ q)[1][:, -1]
    const = np.concatenate([t[:, :-4].mean(0), mean_q]) if t.shape[1] > 4 else mean_q
    return pose_metrics(torch.from_numpy(np.tile(const, (len(test), 1))), test)


def pose_task(cfg: PoseConfig) -> HeadTask:
    """The :class:`HeadTask` of a pose config (checks the store has the target key)."""
    cfg.data.image_key = resolve_image_key(cfg.data)
    require_image_key(cfg.data.dataset, cfg.data.image_key, job="pose")
    specs = key_specs(cfg.data.dataset)
    key = cfg.pose_key or default_pose_key(cfg.task)
    if key not in specs and cfg.pose_key is None and cfg.task == "3d" and cv.POSE6D_KEY in specs:
        log.info("%s has no %s: using the rotation part of %s", cfg.data.dataset, key, cv.POSE6D_KEY)
        key = cv.POSE6D_KEY
    require_keys(cfg.data.dataset, [key], job=f"pose ({cfg.task})", field="pose_key")
    dim = cv.POSE3D_DIM if cfg.task == "3d" else cv.POSE6D_DIM
    shape, dtype = specs[key]
    if len(shape) != 1 or shape[0] < dim or not np.issubdtype(dtype, np.floating):
        raise DataError(
            f"{cfg.data.dataset}: pose key {key!r} holds {shape} {dtype} per frame; task {cfg.task} needs "
            f"a float vector of {dim} values ({'qx qy qz qw' if dim == 4 else 'x y z qx qy qz qw'}); "
            f"choose another with --set pose_key=KEY or --task"
        )

    # Targets (and predictions) hold positions in position_unit; metrics and the baseline get metres.
    scale = 1000.0 if cfg.task == "6d" and cfg.position_unit == "mm" else 1.0

    def target_fn(batch: dict[str, torch.Tensor]) -> torch.Tensor:
        y = batch[key].float()[:, -dim:]  # 3d from a 6Dpose: its quaternion
        if scale != 1.0:
            y = torch.cat([y[:, :3] * scale, y[:, 3:]], 1)
        return y

    def in_metres(y: torch.Tensor) -> torch.Tensor:
        return y if scale == 1.0 else torch.cat([y[:, :3] / scale, y[:, 3:]], 1)

    def metrics_fn(pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
        return pose_metrics(in_metres(pred), in_metres(target))

    def baseline_fn(train: torch.Tensor, test: torch.Tensor) -> dict[str, float]:
        return constant_baseline(in_metres(train), in_metres(test))

    def loss_fn(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        loss = quaternion_angle_loss(pred[:, -4:], target[:, -4:])
        if cfg.task == "6d":
            loss = loss + cfg.position_weight * F.mse_loss(pred[:, :3], target[:, :3])
        return loss

    return HeadTask(
        name=f"pose-{cfg.task}",
        keys=[key],
        out_dim=dim,
        target_fn=target_fn,
        loss_fn=loss_fn,
        metrics_fn=metrics_fn,
        best_key="rot_mae_rad",
        baseline_fn=baseline_fn,
        summary_extra={
            "task": cfg.task,
            "target_key": key,
            "units": {"rotation": "rad", "position": "mm", "predicted_position": cfg.position_unit},
        },
        verdict_keys=["rot_mae_rad", "pos_mae_mm"] if cfg.task == "6d" else ["rot_mae_rad"],
        contact_default=True,
    )


def run_pose(cfg: PoseConfig, out: Path, *, resume: bool = False) -> dict[str, Any]:
    """Train a pose head per ``cfg`` into run directory ``out``; returns the summary (summary.json)."""
    return run_head_job(cfg, out, pose_task(cfg), resume=resume)
