"""`unit-collect train KIND ...`: one command per kind of :data:`training.kinds.JOB_KINDS`, plus
`train describe` and `bench train`.

Each command is built from its kind (:func:`kind_command`): DATASET, ``--out``, ``--preset`` with the
kind's presets, ``--representation`` for kinds that train on one, the options every job takes
(:mod:`unit_collect.app.cli.job_runner`), where it runs (``--executor``, :mod:`unit_collect.app.cli.submit`)
and the kind's own shortcut flags (:data:`SHORTCUTS`: ``--no-vq``, ``--task``, ...; a kind without any
still takes every field through ``--set``). The job resolves its config (preset < --config FILE < flags
< --set key=value), writes a run directory (docs/training.md) and exits 0 when done, 1 when it failed
(progress.json says why), 2 for bad arguments or inputs, 3 when stopped by SIGTERM/SIGINT (resumable with
--resume). ``--nproc-per-node N`` runs it under torchrun (DDP, N processes per node).
"""

from __future__ import annotations

import inspect
import json
from collections.abc import Callable
from enum import Enum
from pathlib import Path
from typing import Any

import typer

from training.kinds import JOB_KINDS, JobKind
from training.launch import EXIT_CANCELLED, EXIT_FAILED, EXIT_USAGE
from unit_collect.app.cli import policy as policy_cli
from unit_collect.app.cli import submit
from unit_collect.app.cli.job_runner import (
    _JOB_PARAMETERS,
    CONFIG_OPTION,
    OUT_OPTION,
    PRESET_OPTION,
    SET_OPTION,
    DeviceName,
    JobOptions,
    Shortcuts,
    Values,
    fail,
    job_command,
    path_arg,
    relaunch_under_torchrun,
    resolve_config,
    run_training_command,
)

# The shared pieces lived here before unit_collect.app.cli.job_runner: their old spellings still work.
__all__ = [
    "CONFIG_OPTION",
    "EXIT_CANCELLED",
    "EXIT_FAILED",
    "EXIT_USAGE",
    "OUT_OPTION",
    "PRESET_OPTION",
    "SET_OPTION",
    "SHORTCUTS",
    "DeviceName",
    "JobOptions",
    "job_command",
    "kind_command",
    "path_arg",
    "register",
]


class PresetName(str, Enum):
    paper = "paper"
    small = "small"
    tiny = "tiny"
    cpu = "cpu"


class TaskName(str, Enum):
    d3 = "3d"
    d6 = "6d"


class BackboneName(str, Enum):
    unit = "unit"
    resnet34 = "resnet34-scratch"
    cnn = "cnn-scratch"


def _pretrain_flags(v: Values) -> Values:
    flags: Values = {}
    if v["no_vq"]:
        flags["model"] = {"use_vq": False}
    if v["no_disc"]:
        flags["disc"] = {"enabled": False}
    if v["other"] is not None:
        flags["other_dataset"] = path_arg(v["other"])
    if v["lpips"] is not None:
        flags["loss"] = {"lpips_path": path_arg(v["lpips"])}
    return flags


def _head_flags(v: Values) -> Values:
    flags: Values = {}
    if v["backbone"] is not None:
        flags["backbone"] = v["backbone"].value
    if v["finetune"]:
        flags["finetune"] = True
    if v["eval_every"] is not None:
        flags["eval_every"] = v["eval_every"]
    if v.get("task") is not None:
        flags["task"] = v["task"].value
    return flags


_HEAD_PARAMETERS = (
    (
        "backbone",
        BackboneName | None,
        typer.Option(None, "--backbone", help="unit (pretrained, the default) or a from-scratch baseline."),
    ),
    (
        "finetune",
        bool,
        typer.Option(False, "--finetune", help="Train the UniT encoder too (paper's Fine-Tune)."),
    ),
    (
        "eval_every",
        int | None,
        typer.Option(None, "--eval-every", min=1, help="Epochs between evaluations (paper: 10)."),
    ),
)

#: The kinds' own flags (CLI words only: everything else comes from the kind in training.kinds).
SHORTCUTS: dict[str, Shortcuts] = {
    "pretrain": Shortcuts(
        help="Pretrain the UniT VQGAN (encoder, quantizer, decoder, PatchGAN) on every frame of DATASET.",
        dataset_help="Episode store to pretrain on (every frame).",
        parameters=(
            (
                "no_vq",
                bool,
                typer.Option(False, "--no-vq", help="Ablation: no quantizer (encoder -> decoder)."),
            ),
            ("no_disc", bool, typer.Option(False, "--no-disc", help="Ablation: no discriminator.")),
            (
                "other",
                Path | None,
                typer.Option(None, "--other", help="Store of other objects for the Fig. 3 grids."),
            ),
            (
                "lpips",
                Path | None,
                typer.Option(None, "--lpips", help="Local LPIPS weights (file or dir); none = L1 only."),
            ),
        ),
        flags=_pretrain_flags,
    ),
    "pose": Shortcuts(
        help="Train the 3D/6D pose head on the (frozen) UniT latent; metrics on held-out episodes.",
        dataset_help="Episode store with tactile images and 3Dpose/6Dpose.",
        parameters=(
            *_HEAD_PARAMETERS,
            (
                "task",
                TaskName | None,
                typer.Option(None, "--task", help="3d (rotation, default) or 6d (position + rotation)."),
            ),
        ),
        flags=_head_flags,
    ),
    "classify": Shortcuts(
        help="Train the classification head (labels from the `label` key or episode metadata); accuracy.",
        dataset_help="Episode store with tactile images and labels.",
        parameters=_HEAD_PARAMETERS,
        flags=_head_flags,
    ),
    "policy": policy_cli.SHORTCUTS,
}


def kind_command(kind: JobKind, shortcuts: Shortcuts | None = None) -> Callable[..., None]:
    """The ``unit-collect train KIND`` command of a job kind (see the module docstring)."""
    shortcuts = shortcuts or Shortcuts(help=kind.title + ".", dataset_help="Episode store to train on.")
    choice = Enum(f"{kind.name.title()}Preset", {p: p for p in kind.presets}, type=str)  # type: ignore[misc]
    default = "paper" if "paper" in kind.presets else next(iter(kind.presets))
    preset_help = f"Preset: {', '.join(kind.presets)} (default {default}; on --resume: the saved one)."
    own: list[tuple[str, Any, Any]] = [
        ("dataset", Path, typer.Argument(..., help=shortcuts.dataset_help)),
        ("out", Path, OUT_OPTION),
        ("preset", choice | None, typer.Option(None, "--preset", help=preset_help)),
    ]
    if kind.needs_representation:
        required = kind.representation_required
        own.append(
            (
                "representation",
                Path if required else Path | None,
                typer.Option(
                    ... if required else None,
                    "--representation",
                    help="Pretraining run dir or checkpoint" + ("." if required else " (backbone unit)."),
                ),
            )
        )
    groups = (
        (own + list(shortcuts.parameters), None),
        (list(_JOB_PARAMETERS), JobOptions),
        (list(submit.EXECUTOR_PARAMETERS), submit.ExecutorOptions),
    )

    def command(**values: Any) -> None:
        job = JobOptions(**{name: values.pop(name) for name, _, _ in _JOB_PARAMETERS})
        where = submit.ExecutorOptions(
            **{name: values.pop(name) for name, _, _ in submit.EXECUTOR_PARAMETERS}
        )
        dataset, out, preset = values.pop("dataset"), values.pop("out"), values.pop("preset")
        representation = values.pop("representation", None)
        flags: Values = {"data": {"dataset": path_arg(dataset)}}
        if representation is not None:
            flags["representation"] = path_arg(representation)
        flags.update(shortcuts.flags(values))
        try:
            preset_name = shortcuts.preset(values, None if preset is None else preset.value)
        except ValueError as exc:
            raise fail(str(exc)) from None
        cfg = resolve_config(
            kind.model, preset=preset_name, presets=dict(kind.presets), out=out, job=job, flags=flags
        )
        if where.executor != submit.ExecutorName.local:
            raise typer.Exit(submit.submit_job(kind, cfg, out=out, job=job, where=where))
        where.refuse_cluster_options()
        relaunch_under_torchrun(job, out)
        run_training_command(kind.load_entry_point(), cfg, out=out, job=job)

    parameters = [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=kind_)
        for group, _ in groups
        for name, kind_, option in group
    ]
    command.__signature__ = inspect.Signature(parameters, return_annotation=None)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in parameters} | {"return": None}
    command.__doc__ = shortcuts.help
    command.__name__ = kind.name
    return command


def _describe(
    preset: PresetName | None = PRESET_OPTION,
    no_vq: bool = typer.Option(False, "--no-vq", help="Describe the w/o-VQ ablation."),
    config: Path | None = CONFIG_OPTION,
    set_: list[str] | None = SET_OPTION,
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Parameter counts (encoder, decoder, quantizer, discriminator, pose head) and the latent shape."""
    import torch

    from training.config import HEAD_PRESETS, PRESETS, ConfigError, HeadConfig, PretrainConfig, build_config
    from training.pose_head import PoseHead, count_trainable
    from training.vqgan import describe

    flags: dict[str, Any] = {"data": {"dataset": "-"}}
    if no_vq:
        flags["model"] = {"use_vq": False}
    try:
        cfg = build_config(
            PretrainConfig,
            preset=None if preset is None else preset.value,
            presets=PRESETS,
            file=config,
            flags=flags,
            overrides=set_,
        )
    except ConfigError as exc:
        raise fail(str(exc)) from None
    info = describe(cfg)
    with torch.device("meta"):
        # The head a pose job of the same preset trains (tiny has a smaller one).
        head_cfg = HeadConfig.model_validate(HEAD_PRESETS.get(cfg.preset, {}).get("head", {}))
        head = PoseHead(cfg.model.latent_shape, 4, head_cfg)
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
    from training.config import ConfigError

    if threads is not None:
        torch.set_num_threads(threads)

    try:
        result = bench_train(presets, device=device.value, steps=steps, batch_size=batch_size, loader=loader)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    typer.echo(json.dumps(result.model_dump(), indent=2) if as_json else format_table(result))


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the `train` group (one command per job kind, and describe), `bench train`, `bench policy` and
    `bench jobs`."""
    train_app = typer.Typer(
        help="Train UniT and its downstream heads (run directories: docs/training.md).", no_args_is_help=True
    )
    for kind in JOB_KINDS.values():
        train_app.command(kind.name)(kind_command(kind, SHORTCUTS.get(kind.name)))
    train_app.command("describe")(_describe)
    app.add_typer(train_app, name="train")
    bench.command("train")(_bench_train)
    policy_cli.register_bench(bench)
    submit.register_bench(bench)
