"""`unit-collect train ...` (pretrain, pose, classify, describe; policy when present) and `bench train`.

Each job resolves its config (preset < --config FILE < flags < --set key=value), writes a run directory
(docs/training.md) and exits 0 when done, 1 when it failed (progress.json says why), 2 for bad
arguments or inputs, 3 when stopped by SIGTERM/SIGINT (resumable with --resume). ``--nproc-per-node N``
re-launches the same command under torchrun (DDP, one process per GPU).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from enum import Enum
from pathlib import Path
from typing import Any

import typer

log = logging.getLogger(__name__)

EXIT_FAILED, EXIT_USAGE, EXIT_CANCELLED = 1, 2, 3


class PresetName(str, Enum):
    paper = "paper"
    small = "small"
    tiny = "tiny"


class DeviceName(str, Enum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class TaskName(str, Enum):
    d3 = "3d"
    d6 = "6d"


class BackboneName(str, Enum):
    unit = "unit"
    resnet34 = "resnet34-scratch"
    cnn = "cnn-scratch"


_PRESET = typer.Option(PresetName.paper, "--preset", help="Architecture/schedule preset (tiny: CPU tests).")
_EPOCHS = typer.Option(None, "--epochs", min=1, help="Epochs to train.")
_STEPS = typer.Option(None, "--steps", min=1, help="Optimiser steps to train (wins over --epochs).")
_BATCH = typer.Option(None, "--batch-size", min=1, help="Per-process batch size.")
_DEVICE = typer.Option(None, "--device", help="cpu, cuda or auto (default: the config's, auto).")
_RESUME = typer.Option(False, "--resume", help="Continue the run in --out from checkpoints/latest.pt.")
_CONFIG = typer.Option(None, "--config", help="JSON or YAML file shaped like config.json.")
_SET = typer.Option(None, "--set", help="Override a field: section.field=value (repeatable).")
_SEED = typer.Option(None, "--seed", min=0, help="Seed of everything, data order included.")
_WORKERS = typer.Option(None, "--num-workers", min=0, help="DataLoader worker processes.")
_NPROC = typer.Option(None, "--nproc-per-node", min=1, help="Re-launch under torchrun with N processes.")
_OUT = typer.Option(..., "--out", help="Run directory to write.")


def _fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def _trainer_flags(
    epochs: int | None,
    steps: int | None,
    batch_size: int | None,
    device: DeviceName | None,
    seed: int | None,
    num_workers: int | None,
) -> dict[str, Any]:
    flags: dict[str, Any] = {}
    for name, value in (
        ("epochs", epochs),
        ("steps", steps),
        ("batch_size", batch_size),
        ("seed", seed),
        ("num_workers", num_workers),
    ):
        if value is not None:
            flags[name] = value
    if device is not None:
        flags["device"] = device.value
    return flags


def _relaunch_torchrun(nproc: int) -> None:
    """Run this same command under torchrun with ``nproc`` processes (minus --nproc-per-node) and exit."""
    args = sys.argv[1:]
    cleaned: list[str] = []
    skip = False
    for a in args:
        if skip:
            skip = False
            continue
        if a == "--nproc-per-node":
            skip = True
            continue
        if a.startswith("--nproc-per-node="):
            continue
        cleaned.append(a)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc-per-node={nproc}",
        "--no-python",
        sys.argv[0],
        *cleaned,
    ]
    typer.echo("launching: " + " ".join(cmd), err=True)
    raise typer.Exit(subprocess.call(cmd))


def _resolve(
    model: type,
    *,
    preset: str,
    presets: dict,
    out: Path,
    resume: bool,
    file: Path | None,
    flags: dict[str, Any],
    overrides: list[str] | None,
) -> Any:
    from training.config import ConfigError, build_config
    from training.rundir import RunDir

    base = None
    if resume:
        run = RunDir(out)
        if not run.exists():
            raise _fail(f"cannot resume: {out} holds no run (no config.json)")
        base = run.read_config()
    try:
        return build_config(
            model, preset=preset, presets=presets, file=file, flags=flags, overrides=overrides, base=base
        )
    except ConfigError as exc:
        raise _fail(str(exc)) from None


def _run(fn: Any, cfg: Any, out: Path, resume: bool) -> None:
    """Run a job and map its outcome to the exit code; print the summary's headline."""
    from training.data import DataError
    from training.losses import LPIPSWeightsError
    from training.rundir import RunDirError
    from training.trainer import JobCancelled
    from training.vqgan import CheckpointError

    try:
        summary = fn(cfg, out, resume=resume)
    except JobCancelled as exc:
        raise _fail(f"{exc} (run dir {out})", EXIT_CANCELLED) from None
    except (DataError, CheckpointError, LPIPSWeightsError, RunDirError, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None
    except Exception as exc:
        raise _fail(f"{type(exc).__name__}: {exc} (see {out}/train.log)", EXIT_FAILED) from None
    if int(os.environ.get("RANK", "0")) != 0:
        return  # under torchrun only rank 0 reports
    headline = summary.get("final") or summary.get("final_eval") or {}
    typer.echo(json.dumps({"run_dir": str(out), "steps": summary.get("steps"), **headline}, default=float))


def _pretrain(
    dataset: Path = typer.Argument(..., help="Episode store to pretrain on (every frame)."),
    out: Path = _OUT,
    preset: PresetName = _PRESET,
    no_vq: bool = typer.Option(False, "--no-vq", help="Ablation: no quantizer (encoder -> decoder)."),
    no_disc: bool = typer.Option(False, "--no-disc", help="Ablation: no discriminator."),
    epochs: int | None = _EPOCHS,
    steps: int | None = _STEPS,
    batch_size: int | None = _BATCH,
    device: DeviceName | None = _DEVICE,
    resume: bool = _RESUME,
    config: Path | None = _CONFIG,
    set_: list[str] | None = _SET,
    seed: int | None = _SEED,
    num_workers: int | None = _WORKERS,
    other: Path | None = typer.Option(None, "--other", help="Store of other objects for the Fig. 3 grids."),
    lpips: Path | None = typer.Option(
        None, "--lpips", help="Local LPIPS weights (file or dir); none = L1 only."
    ),
    nproc_per_node: int | None = _NPROC,
) -> None:
    """Pretrain the UniT VQGAN (encoder, quantizer, decoder, PatchGAN) on every frame of DATASET."""
    if nproc_per_node and "LOCAL_RANK" not in os.environ:
        _relaunch_torchrun(nproc_per_node)
    from training.config import PRESETS, PretrainConfig
    from training.pretrain import run_pretrain

    flags: dict[str, Any] = {"data": {"dataset": str(dataset)}}
    trainer = _trainer_flags(epochs, steps, batch_size, device, seed, num_workers)
    if trainer:
        flags["trainer"] = trainer
    if no_vq:
        flags["model"] = {"use_vq": False}
    if no_disc:
        flags["disc"] = {"enabled": False}
    if other is not None:
        flags["other_dataset"] = str(other)
    if lpips is not None:
        flags["loss"] = {"lpips_path": str(lpips)}
    cfg = _resolve(
        PretrainConfig,
        preset=preset.value,
        presets=PRESETS,
        out=out,
        resume=resume,
        file=config,
        flags=flags,
        overrides=set_,
    )
    _run(run_pretrain, cfg, out, resume)


def _head_flags(
    dataset: Path,
    representation: Path | None,
    backbone: BackboneName | None,
    finetune: bool,
    eval_every: int | None,
    trainer: dict[str, Any],
) -> dict[str, Any]:
    # Only what was given: on --resume, unset options keep the saved config's values.
    flags: dict[str, Any] = {"data": {"dataset": str(dataset)}}
    if backbone is not None:
        flags["backbone"] = backbone.value
    if finetune:
        flags["finetune"] = True
    if representation is not None:
        flags["representation"] = str(representation)
    if eval_every is not None:
        flags["eval_every"] = eval_every
    if trainer:
        flags["trainer"] = trainer
    return flags


_REPR = typer.Option(None, "--representation", help="Pretraining run dir or checkpoint (backbone unit).")
_BACKBONE = typer.Option(
    None, "--backbone", help="unit (pretrained, the default) or a from-scratch baseline."
)
_FINETUNE = typer.Option(False, "--finetune", help="Train the UniT encoder too (paper's Fine-Tune).")
_EVAL_EVERY = typer.Option(None, "--eval-every", min=1, help="Epochs between evaluations (paper: 10).")


def _pose(
    dataset: Path = typer.Argument(..., help="Episode store with tactile images and 3Dpose/6Dpose."),
    representation: Path | None = _REPR,
    task: TaskName | None = typer.Option(
        None, "--task", help="3d (rotation, default) or 6d (position + rotation)."
    ),
    out: Path = _OUT,
    backbone: BackboneName | None = _BACKBONE,
    finetune: bool = _FINETUNE,
    preset: PresetName = _PRESET,
    epochs: int | None = _EPOCHS,
    steps: int | None = _STEPS,
    batch_size: int | None = _BATCH,
    device: DeviceName | None = _DEVICE,
    resume: bool = _RESUME,
    config: Path | None = _CONFIG,
    set_: list[str] | None = _SET,
    seed: int | None = _SEED,
    num_workers: int | None = _WORKERS,
    eval_every: int | None = _EVAL_EVERY,
    nproc_per_node: int | None = _NPROC,
) -> None:
    """Train the 3D/6D pose head on the (frozen) UniT latent; metrics on held-out episodes."""
    if nproc_per_node and "LOCAL_RANK" not in os.environ:
        _relaunch_torchrun(nproc_per_node)
    from training.config import HEAD_PRESETS, PoseConfig
    from training.pose import run_pose

    trainer = _trainer_flags(epochs, steps, batch_size, device, seed, num_workers)
    flags = _head_flags(dataset, representation, backbone, finetune, eval_every, trainer)
    if task is not None:
        flags["task"] = task.value
    cfg = _resolve(
        PoseConfig,
        preset=preset.value,
        presets=HEAD_PRESETS,
        out=out,
        resume=resume,
        file=config,
        flags=flags,
        overrides=set_,
    )
    _run(run_pose, cfg, out, resume)


def _classify(
    dataset: Path = typer.Argument(..., help="Episode store with tactile images and labels."),
    representation: Path | None = _REPR,
    out: Path = _OUT,
    backbone: BackboneName | None = _BACKBONE,
    finetune: bool = _FINETUNE,
    preset: PresetName = _PRESET,
    epochs: int | None = _EPOCHS,
    steps: int | None = _STEPS,
    batch_size: int | None = _BATCH,
    device: DeviceName | None = _DEVICE,
    resume: bool = _RESUME,
    config: Path | None = _CONFIG,
    set_: list[str] | None = _SET,
    seed: int | None = _SEED,
    num_workers: int | None = _WORKERS,
    eval_every: int | None = _EVAL_EVERY,
    nproc_per_node: int | None = _NPROC,
) -> None:
    """Train the classification head (labels from the `label` key or episode metadata); accuracy."""
    if nproc_per_node and "LOCAL_RANK" not in os.environ:
        _relaunch_torchrun(nproc_per_node)
    from training.classify import run_classify
    from training.config import HEAD_PRESETS, ClassifyConfig

    trainer = _trainer_flags(epochs, steps, batch_size, device, seed, num_workers)
    flags = _head_flags(dataset, representation, backbone, finetune, eval_every, trainer)
    cfg = _resolve(
        ClassifyConfig,
        preset=preset.value,
        presets=HEAD_PRESETS,
        out=out,
        resume=resume,
        file=config,
        flags=flags,
        overrides=set_,
    )
    _run(run_classify, cfg, out, resume)


def _describe(
    preset: PresetName = _PRESET,
    no_vq: bool = typer.Option(False, "--no-vq", help="Describe the w/o-VQ ablation."),
    config: Path | None = _CONFIG,
    set_: list[str] | None = _SET,
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Parameter counts (encoder, decoder, quantizer, discriminator, pose head) and the latent shape."""
    import torch

    from training.config import PRESETS, ConfigError, HeadConfig, PretrainConfig, build_config
    from training.pose_head import PoseHead, count_trainable
    from training.vqgan import describe

    flags: dict[str, Any] = {"data": {"dataset": "-"}}
    if no_vq:
        flags["model"] = {"use_vq": False}
    try:
        cfg = build_config(
            PretrainConfig, preset=preset.value, presets=PRESETS, file=config, flags=flags, overrides=set_
        )
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    info = describe(cfg)
    with torch.device("meta"):
        head = PoseHead(cfg.model.latent_shape, 4, HeadConfig())
    info["parameters"]["pose_head_3d"] = count_trainable(head)
    info["parameters_millions"]["pose_head_3d"] = round(info["parameters"]["pose_head_3d"] / 1e6, 2)
    if as_json:
        typer.echo(json.dumps(info, indent=2))
        return
    typer.echo(f"preset {info['preset']}: input {info['input_shape']} -> latent {info['latent_shape']}")
    for name, n in info["parameters"].items():
        typer.echo(f"  {name:14s} {n:>12,d}  ({n / 1e6:.2f} M)")


def _bench_train(
    presets: list[str] = typer.Option(["tiny", "paper"], "--preset", help="Presets to measure (repeatable)."),
    device: DeviceName = typer.Option(DeviceName.auto, "--device", help="cpu, cuda or auto."),
    steps: int = typer.Option(2, "--steps", min=1, help="Timed steps per measurement (after one warm-up)."),
    batch_size: int | None = typer.Option(
        None, "--batch-size", min=1, help="Batch (default: 2 CPU, 32 GPU)."
    ),
    loader: bool = typer.Option(True, "--loader/--no-loader", help="Also measure the loader's samples/s."),
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="torch CPU threads (default: torch's)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Pretraining and pose-head images/s per preset (AMP too on GPU), with the loader's samples/s."""
    import torch

    from training.bench import bench_train, format_table

    if threads is not None:
        torch.set_num_threads(threads)

    result = bench_train(presets, device=device.value, steps=steps, batch_size=batch_size, loader=loader)
    typer.echo(json.dumps(result.model_dump(), indent=2) if as_json else format_table(result))


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the `train` group (and `policy` from training.policy.cli) and `bench train`."""
    train_app = typer.Typer(
        help="Train UniT and its downstream heads (run directories: docs/training.md).", no_args_is_help=True
    )
    train_app.command("pretrain")(_pretrain)
    train_app.command("pose")(_pose)
    train_app.command("classify")(_classify)
    train_app.command("describe")(_describe)
    # The diffusion policy's commands live beside its code in training/policy (torch-free at import).
    from training.policy import cli as policy_cli

    policy_cli.register(train_app)
    app.add_typer(train_app, name="train")
    bench.command("train")(_bench_train)
    policy_cli.register_bench(bench)
