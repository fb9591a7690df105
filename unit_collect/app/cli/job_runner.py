"""Running one training job from the command line: the options every job takes, config resolution and
exit codes (``training.launch``: 0 done, 1 failed, 2 usage, 3 cancelled).

Used by :mod:`unit_collect.app.cli.train`, which builds one ``unit-collect train KIND`` command per kind of
the registry (:data:`training.kinds.JOB_KINDS`). Public pieces: :class:`JobOptions` and
:func:`job_command` (the shared trainer options), :func:`relaunch_under_torchrun` (``--nproc-per-node``),
:func:`run_training_command` (resolve the config and run the job with these exit codes), :func:`path_arg`,
and the shared typer options ``OUT_OPTION`` / ``PRESET_OPTION`` / ``CONFIG_OPTION`` / ``SET_OPTION``
(``PRESET_OPTION`` defaults to None, "not given": paper for a new run, the saved preset on --resume).
"""

from __future__ import annotations

import functools
import inspect
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, get_type_hints

import typer

from training.launch import EXIT_CANCELLED, EXIT_FAILED, EXIT_USAGE

# No default value: on --resume a preset that was not given keeps the saved run's (paper for a new run).
PRESET_OPTION = typer.Option(
    None,
    "--preset",
    help="Architecture/schedule preset: paper (default), small, cpu (learns on a laptop CPU), tiny (tests).",
)
CONFIG_OPTION = typer.Option(None, "--config", help="JSON or YAML file shaped like config.json.")
SET_OPTION = typer.Option(
    None,
    "--set",
    help="Override a config field by its path in config.json: field=value or section.field=value, "
    "e.g. pose_key=6Dpose, data.image_key=gel, trainer.log_every=5 (repeatable).",
)
OUT_OPTION = typer.Option(..., "--out", help="Run directory to write.")


Values = dict[str, Any]


@dataclass(frozen=True)
class Shortcuts:
    """A kind's own command-line words: its help, its flags and how their values become config fields.

    ``parameters`` are (name, type, typer option); ``flags(values)`` turns the given ones into config
    fields (only what was given: on --resume the rest stays as saved); ``preset(values, preset)`` may
    name the preset from a flag (the policy's ``--tiny``; a ValueError is a usage error)."""

    help: str
    dataset_help: str
    parameters: tuple[tuple[str, Any, Any], ...] = ()
    flags: Callable[[Values], Values] = field(default=lambda values: {})
    preset: Callable[[Values, str | None], str | None] = field(default=lambda values, preset: preset)


class DeviceName(str, Enum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


@dataclass(frozen=True)
class JobOptions:
    """The options every training job takes, as added by :func:`job_command` (None: not given)."""

    epochs: int | None
    steps: int | None
    batch_size: int | None
    device: DeviceName | None
    resume: bool
    auto_resume: bool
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

    def resumes(self, out: Path) -> bool:
        """Whether this run continues ``out``: ``--resume``, or ``--auto-resume`` and a checkpoint there."""
        from training.rundir import RunDir

        return self.resume or (self.auto_resume and RunDir(out).can_resume())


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
    (
        "auto_resume",
        bool,
        typer.Option(
            False,
            "--auto-resume",
            help="Continue the run in --out when it holds a checkpoint, else start it (what a requeued "
            "or resumed queue job runs).",
        ),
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
        typer.Option(None, "--nproc-per-node", min=1, help="Run under torchrun with N processes per node."),
    ),
)


def with_options(fn: Callable[..., None], holder: str, cls: type, parameters: tuple) -> Callable[..., None]:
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
    return with_options(fn, "job", JobOptions, _JOB_PARAMETERS)


def path_arg(path: Path) -> str:
    """A path option as config.json keeps it: absolute (not resolved: symlinks stay as given), so a
    resume from another working directory names the same files and its input check compares like with
    like."""
    return str(path.absolute())


def fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def relaunch_under_torchrun(job: JobOptions, out: Path) -> None:
    """With ``--nproc-per-node N`` (and not inside a torchrun worker): run this same command as N workers
    under torchrun (standalone, or with the rendezvous of the SLURM step it runs in) and exit with the
    job's code. Otherwise return at once."""
    from training.launch import LaunchError, is_worker, run_under_torchrun, strip_option

    if not job.nproc_per_node or is_worker():
        return
    worker = [sys.executable, "-m", "unit_collect.app.cli", *strip_option(sys.argv[1:], "--nproc-per-node")]
    try:
        code = run_under_torchrun(job.nproc_per_node, worker, out)
    except LaunchError as exc:
        raise fail(str(exc)) from None
    raise typer.Exit(code)


def resolve_config(
    model: type, *, preset: str | None, presets: dict, out: Path, job: JobOptions, flags: dict[str, Any]
) -> Any:
    """The job's config: ``presets[preset]`` < --config < ``flags`` + the trainer flags < --set, or the saved
    config on a resume, refusing a preset or architecture field the command line changes (the checkpoint
    holds weights of the saved architecture) and other inputs."""
    from training.config import ConfigError, architecture_changes, build_config, input_changes
    from training.rundir import RunDir

    trainer = job.trainer_flags()
    if trainer:
        flags = {**flags, "trainer": trainer}
    base = None
    if job.resumes(out):
        run = RunDir(out)
        if not run.exists():
            raise fail(f"cannot resume: {out} holds no run (no config.json)")
        try:
            base = run.read_config()
        except (OSError, ValueError) as exc:
            raise fail(f"cannot resume: {run.config_path} is not readable JSON ({exc})") from None
        saved_job, this_job = base.get("job"), model.model_fields["job"].default
        if saved_job != this_job:
            raise fail(
                f"cannot resume: {out} is a {saved_job} run, not a {this_job} run; "
                f"resume it with `unit-collect train {saved_job} ... --resume`"
            )
        saved_preset = base.get("preset")
        if preset is not None and saved_preset is not None and preset != saved_preset:
            raise fail(f"run {out} was trained with preset {saved_preset}; drop --preset or start a new run")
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
        raise fail(str(exc)) from None
    changes = architecture_changes(model, base, cfg) if base is not None else []
    if changes:
        raise fail(
            f"run {out} was trained with another architecture than the command line asks for "
            f"({'; '.join(changes)}); drop those options or start a new run"
        )
    changes = input_changes(model, base, cfg) if base is not None else []
    if changes:
        raise fail(
            f"run {out} was trained on other inputs than the command line gives "
            f"({'; '.join(changes)}); give the same ones to resume, or start a new run"
        )
    return cfg


def run_training_command(fn: Callable[..., dict[str, Any]], cfg: Any, *, out: Path, job: JobOptions) -> None:
    """Run ``fn(cfg, out, resume=...)``, map its outcome to the exit code and print the summary's
    headline (rank 0 only)."""
    from training.trainer import USER_ERRORS, JobCancelled

    try:
        summary = fn(cfg, out, resume=job.resumes(out))
    except JobCancelled as exc:
        # Not an error: the run is resumable (progress.json says cancelled).
        typer.echo(f"cancelled: {exc} (run dir {out})", err=True)
        raise typer.Exit(EXIT_CANCELLED) from None
    except (*USER_ERRORS, FileNotFoundError) as exc:
        raise fail(str(exc)) from None
    except Exception as exc:
        raise fail(f"{type(exc).__name__}: {exc} (see {out}/train.log)", EXIT_FAILED) from None
    if int(os.environ.get("RANK", "0")) != 0:
        return  # under torchrun only rank 0 reports
    headline = summary.get("final") or summary.get("final_eval") or {}
    line: dict[str, Any] = {"run_dir": str(out), "steps": summary.get("steps"), **headline}
    verdict = summary.get("verdict")
    if isinstance(verdict, dict) and verdict.get("text"):
        # In words first, then in the last line (kept one JSON object: scripts parse it).
        mark = "better than baseline" if verdict.get("better_than_baseline") else "NO BETTER THAN BASELINE"
        typer.echo(f"verdict ({mark}): {verdict['text']}")
        line["verdict"] = verdict["text"]
        line["better_than_baseline"] = bool(verdict.get("better_than_baseline"))
    typer.echo(json.dumps(line, default=float))
