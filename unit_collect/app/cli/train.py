"""`unit-collect train ...` (pretrain, pose, classify, describe; policy when present) and `bench train`.

Each job resolves its config (preset < --config FILE < flags < --set key=value), writes a run directory
(docs/training.md) and exits 0 when done, 1 when it failed (progress.json says why), 2 for bad
arguments or inputs, 3 when stopped by SIGTERM/SIGINT (resumable with --resume). ``--nproc-per-node N``
re-launches the same command under torchrun (DDP, one process per GPU).

Public pieces for other job commands (``unit_collect.app.cli.policy`` uses them): :func:`job_command` adds the
shared trainer options (gathered in :class:`JobOptions`), :func:`relaunch_under_torchrun` handles
``--nproc-per-node``, :func:`run_job` resolves the config and runs the job with these exit codes, and
``OUT_OPTION`` / ``PRESET_OPTION`` / ``CONFIG_OPTION`` / ``SET_OPTION`` are the shared typer options
(``PRESET_OPTION`` defaults to None, "not given": paper for a new run, the saved preset on --resume, and
a different one is refused there, as is any changed architecture field).
"""

from __future__ import annotations

import functools
import inspect
import json
import logging
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, get_type_hints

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


# No default value: on --resume a preset that was not given keeps the saved run's (paper for a new run).
PRESET_OPTION = typer.Option(
    None, "--preset", help="Architecture/schedule preset: paper (default), small, tiny (CPU tests)."
)
CONFIG_OPTION = typer.Option(None, "--config", help="JSON or YAML file shaped like config.json.")
SET_OPTION = typer.Option(
    None,
    "--set",
    help="Override a config field by its path in config.json: field=value or section.field=value, "
    "e.g. pose_key=6Dpose, data.image_key=gel, trainer.log_every=5 (repeatable).",
)
OUT_OPTION = typer.Option(..., "--out", help="Run directory to write.")


@dataclass(frozen=True)
class JobOptions:
    """The options every training job takes, as added by :func:`job_command` (None: not given)."""

    epochs: int | None
    steps: int | None
    batch_size: int | None
    device: DeviceName | None
    resume: bool
    config: Path | None
    overrides: list[str] | None
    seed: int | None
    num_workers: int | None
    nproc_per_node: int | None

    def trainer_flags(self) -> dict[str, Any]:
        """The ``trainer`` section of the config flags: only what was given (``--resume`` keeps the rest)."""
        flags: dict[str, Any] = {}
        for name in ("epochs", "steps", "batch_size", "seed", "num_workers"):
            value = getattr(self, name)
            if value is not None:
                flags[name] = value
        if self.device is not None:
            flags["device"] = self.device.value
        return flags


# The options of JobOptions as typer parameters, in --help order (``--set`` fills ``overrides``).
_JOB_PARAMETERS = (
    ("epochs", int | None, typer.Option(None, "--epochs", min=1, help="Epochs to train.")),
    (
        "steps",
        int | None,
        typer.Option(None, "--steps", min=1, help="Optimiser steps to train (wins over --epochs)."),
    ),
    ("batch_size", int | None, typer.Option(None, "--batch-size", min=1, help="Per-process batch size.")),
    (
        "device",
        DeviceName | None,
        typer.Option(None, "--device", help="cpu, cuda or auto (default: the config's, auto)."),
    ),
    (
        "resume",
        bool,
        typer.Option(False, "--resume", help="Continue the run in --out from checkpoints/latest.pt."),
    ),
    ("config", Path | None, CONFIG_OPTION),
    ("overrides", list[str] | None, SET_OPTION),
    (
        "seed",
        int | None,
        typer.Option(None, "--seed", min=0, help="Seed of everything, data order included."),
    ),
    (
        "num_workers",
        int | None,
        typer.Option(None, "--num-workers", min=0, help="DataLoader worker processes."),
    ),
    (
        "nproc_per_node",
        int | None,
        typer.Option(None, "--nproc-per-node", min=1, help="Re-launch under torchrun with N processes."),
    ),
)


def _with_options(fn: Callable[..., None], holder: str, cls: type, parameters: tuple) -> Callable[..., None]:
    """``fn`` as a typer command that also takes ``parameters`` (name, type, typer option), gathered into
    ``cls(**values)`` and passed to ``fn`` as the keyword ``holder``. Works with string annotations."""
    hints = get_type_hints(fn)
    own = [
        p.replace(annotation=hints[p.name], kind=inspect.Parameter.KEYWORD_ONLY)
        for p in inspect.signature(fn).parameters.values()
        if p.name != holder
    ]
    shared = [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=kind)
        for name, kind, option in parameters
    ]
    names = [name for name, _, _ in parameters]

    @functools.wraps(fn)
    def command(**kwargs: Any) -> None:
        gathered = cls(**{name: kwargs.pop(name) for name in names})  # before the rest is passed on
        fn(**kwargs, **{holder: gathered})

    command.__signature__ = inspect.Signature([*own, *shared], return_annotation=None)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in (*own, *shared)} | {"return": None}
    return command


def job_command(fn: Callable[..., None]) -> Callable[..., None]:
    """Give a training command the options of :class:`JobOptions`, passed to ``fn`` as ``job=``.

    ``fn`` declares its own arguments and options plus a keyword-only ``job: JobOptions``; typer sees
    ``fn``'s parameters (without ``job``) followed by the shared ones, so every job spells --epochs,
    --resume, --nproc-per-node ... the same way. Works with string annotations (``from __future__``).
    """
    return _with_options(fn, "job", JobOptions, _JOB_PARAMETERS)


def path_arg(path: Path) -> str:
    """A path option as config.json keeps it: absolute (not resolved: symlinks stay as given), so a
    resume from another working directory names the same files and its input check compares like with
    like."""
    return str(path.absolute())


def _name(preset: Enum | None) -> str | None:
    """The value of an optional enum option (None: not given)."""
    return None if preset is None else preset.value


def _fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def relaunch_under_torchrun(job: JobOptions) -> None:
    """With ``--nproc-per-node N`` (and not yet under torchrun): run this same command under torchrun with
    N processes, minus --nproc-per-node, and exit with its status. Otherwise return at once."""
    if not job.nproc_per_node or "LOCAL_RANK" in os.environ:
        return
    cleaned: list[str] = []
    skip = False
    for a in sys.argv[1:]:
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
        f"--nproc-per-node={job.nproc_per_node}",
        "--no-python",
        sys.argv[0],
        *cleaned,
    ]
    typer.echo("launching: " + " ".join(cmd), err=True)
    raise typer.Exit(subprocess.call(cmd))


def _resolve(
    model: type, *, preset: str | None, presets: dict, out: Path, job: JobOptions, flags: dict[str, Any]
) -> Any:
    """The job's config; on --resume the saved one, refusing a preset or architecture field the command
    line changes (the checkpoint holds weights of the saved architecture)."""
    from training.config import ConfigError, architecture_changes, build_config, input_changes
    from training.rundir import RunDir

    base = None
    if job.resume:
        run = RunDir(out)
        if not run.exists():
            raise _fail(f"cannot resume: {out} holds no run (no config.json)")
        try:
            base = run.read_config()
        except (OSError, ValueError) as exc:
            raise _fail(f"cannot resume: {run.config_path} is not readable JSON ({exc})") from None
        saved_job, this_job = base.get("job"), model.model_fields["job"].default
        if saved_job != this_job:
            raise _fail(
                f"cannot resume: {out} is a {saved_job} run, not a {this_job} run; "
                f"resume it with `unit-collect train {saved_job} ... --resume`"
            )
        saved_preset = base.get("preset")
        if preset is not None and saved_preset is not None and preset != saved_preset:
            raise _fail(f"run {out} was trained with preset {saved_preset}; drop --preset or start a new run")
    try:
        cfg = build_config(
            model,
            preset=preset,
            presets=presets,
            file=job.config,
            flags=flags,
            overrides=job.overrides,
            base=base,
        )
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    changes = architecture_changes(model, base, cfg) if base is not None else []
    if changes:
        raise _fail(
            f"run {out} was trained with another architecture than the command line asks for "
            f"({'; '.join(changes)}); drop those options or start a new run"
        )
    changes = input_changes(model, base, cfg) if base is not None else []
    if changes:
        raise _fail(
            f"run {out} was trained on other inputs than the command line gives "
            f"({'; '.join(changes)}); give the same ones to resume, or start a new run"
        )
    return cfg


def run_job(
    fn: Callable[..., dict[str, Any]],
    model: type,
    *,
    preset: str | None,
    presets: dict,
    out: Path,
    job: JobOptions,
    flags: dict[str, Any],
) -> None:
    """Resolve a job's config (``presets[preset]`` < --config < ``flags`` + the trainer flags < --set, or
    the saved config on --resume), run ``fn(cfg, out, resume=...)``, map its outcome to the exit code and
    print the summary's headline (rank 0 only). ``flags`` holds the command's own config fields;
    ``preset`` None = not given (paper for a new run, the saved one on --resume)."""
    from training.trainer import USER_ERRORS, JobCancelled

    trainer = job.trainer_flags()
    if trainer:
        flags = {**flags, "trainer": trainer}
    cfg = _resolve(model, preset=preset, presets=presets, out=out, job=job, flags=flags)
    try:
        summary = fn(cfg, out, resume=job.resume)
    except JobCancelled as exc:
        # Not an error: the run is resumable (progress.json says cancelled).
        typer.echo(f"cancelled: {exc} (run dir {out})", err=True)
        raise typer.Exit(EXIT_CANCELLED) from None
    except (*USER_ERRORS, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None
    except Exception as exc:
        raise _fail(f"{type(exc).__name__}: {exc} (see {out}/train.log)", EXIT_FAILED) from None
    if int(os.environ.get("RANK", "0")) != 0:
        return  # under torchrun only rank 0 reports
    headline = summary.get("final") or summary.get("final_eval") or {}
    typer.echo(json.dumps({"run_dir": str(out), "steps": summary.get("steps"), **headline}, default=float))


@job_command
def _pretrain(
    dataset: Path = typer.Argument(..., help="Episode store to pretrain on (every frame)."),
    out: Path = OUT_OPTION,
    preset: PresetName | None = PRESET_OPTION,
    no_vq: bool = typer.Option(False, "--no-vq", help="Ablation: no quantizer (encoder -> decoder)."),
    no_disc: bool = typer.Option(False, "--no-disc", help="Ablation: no discriminator."),
    other: Path | None = typer.Option(None, "--other", help="Store of other objects for the Fig. 3 grids."),
    lpips: Path | None = typer.Option(
        None, "--lpips", help="Local LPIPS weights (file or dir); none = L1 only."
    ),
    *,
    job: JobOptions,
) -> None:
    """Pretrain the UniT VQGAN (encoder, quantizer, decoder, PatchGAN) on every frame of DATASET."""
    relaunch_under_torchrun(job)
    from training.config import PRESETS, PretrainConfig
    from training.pretrain import run_pretrain

    flags: dict[str, Any] = {"data": {"dataset": path_arg(dataset)}}
    if no_vq:
        flags["model"] = {"use_vq": False}
    if no_disc:
        flags["disc"] = {"enabled": False}
    if other is not None:
        flags["other_dataset"] = path_arg(other)
    if lpips is not None:
        flags["loss"] = {"lpips_path": path_arg(lpips)}
    run_job(
        run_pretrain, PretrainConfig, preset=_name(preset), presets=PRESETS, out=out, job=job, flags=flags
    )


@dataclass(frozen=True)
class HeadOptions:
    """The options the pose and classify heads share (None/False: not given)."""

    representation: Path | None
    backbone: BackboneName | None
    finetune: bool
    eval_every: int | None

    def flags(self) -> dict[str, Any]:
        """Config fields of what was given: on --resume, unset options keep the saved config's values."""
        flags: dict[str, Any] = {}
        if self.backbone is not None:
            flags["backbone"] = self.backbone.value
        if self.finetune:
            flags["finetune"] = True
        if self.representation is not None:
            flags["representation"] = path_arg(self.representation)
        if self.eval_every is not None:
            flags["eval_every"] = self.eval_every
        return flags


_HEAD_PARAMETERS = (
    (
        "representation",
        Path | None,
        typer.Option(None, "--representation", help="Pretraining run dir or checkpoint (backbone unit)."),
    ),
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


def _head_command(fn: Callable[..., None]) -> Callable[..., None]:
    # The options of HeadOptions, passed as ``head=`` (inside job_command, so they come first in --help).
    return _with_options(fn, "head", HeadOptions, _HEAD_PARAMETERS)


def _run_head(
    fn: Callable[..., dict[str, Any]],
    model: type,
    dataset: Path,
    *,
    out: Path,
    preset: PresetName | None,
    head: HeadOptions,
    job: JobOptions,
    **fields: Any,
) -> None:
    """Run a head job (pose, classify) on ``dataset``; ``fields``: the job's own config fields."""
    from training.config import HEAD_PRESETS

    flags: dict[str, Any] = {"data": {"dataset": path_arg(dataset)}, **head.flags(), **fields}
    run_job(fn, model, preset=_name(preset), presets=HEAD_PRESETS, out=out, job=job, flags=flags)


@job_command
@_head_command
def _pose(
    dataset: Path = typer.Argument(..., help="Episode store with tactile images and 3Dpose/6Dpose."),
    task: TaskName | None = typer.Option(
        None, "--task", help="3d (rotation, default) or 6d (position + rotation)."
    ),
    out: Path = OUT_OPTION,
    preset: PresetName | None = PRESET_OPTION,
    *,
    head: HeadOptions,
    job: JobOptions,
) -> None:
    """Train the 3D/6D pose head on the (frozen) UniT latent; metrics on held-out episodes."""
    relaunch_under_torchrun(job)
    from training.config import PoseConfig
    from training.pose import run_pose

    task_field = {} if task is None else {"task": task.value}
    _run_head(run_pose, PoseConfig, dataset, out=out, preset=preset, head=head, job=job, **task_field)


@job_command
@_head_command
def _classify(
    dataset: Path = typer.Argument(..., help="Episode store with tactile images and labels."),
    out: Path = OUT_OPTION,
    preset: PresetName | None = PRESET_OPTION,
    *,
    head: HeadOptions,
    job: JobOptions,
) -> None:
    """Train the classification head (labels from the `label` key or episode metadata); accuracy."""
    relaunch_under_torchrun(job)
    from training.classify import run_classify
    from training.config import ClassifyConfig

    _run_head(run_classify, ClassifyConfig, dataset, out=out, preset=preset, head=head, job=job)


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
            preset=_name(preset),
            presets=PRESETS,
            file=config,
            flags=flags,
            overrides=set_,
        )
    except ConfigError as exc:
        raise _fail(str(exc)) from None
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
        raise _fail(str(exc)) from None
    typer.echo(json.dumps(result.model_dump(), indent=2) if as_json else format_table(result))


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the `train` group (and `policy` from unit_collect.app.cli.policy) and `bench train`."""
    train_app = typer.Typer(
        help="Train UniT and its downstream heads (run directories: docs/training.md).", no_args_is_help=True
    )
    train_app.command("pretrain")(_pretrain)
    train_app.command("pose")(_pose)
    train_app.command("classify")(_classify)
    train_app.command("describe")(_describe)
    # The diffusion policy's commands have their own module (torch-free at import).
    from unit_collect.app.cli import policy as policy_cli

    policy_cli.register(train_app)
    app.add_typer(train_app, name="train")
    bench.command("train")(_bench_train)
    policy_cli.register_bench(bench)
