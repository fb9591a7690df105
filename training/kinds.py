"""The registry of training job kinds: the one list that the CLI, the API, the queue and the forms read.

A :class:`JobKind` says everything the application needs about a training job without importing torch:
its name (the ``unit-collect train NAME`` command, the API's ``kind``), a title, the config model and
its presets, whether it trains on a pretraining run's representation (the dashboard's picker, the
queue's chaining), and the entry point that runs it (a ``module:function`` imported only when the job
runs, in the training process). Derived from :data:`JOB_KINDS`:

- the ``unit-collect train`` commands (``unit_collect.app.cli.train``: one per kind, with the kind's
  presets as ``--preset`` choices; a kind's own shortcut flags are optional extras),
- the API's validation of ``kind`` and ``preset`` and ``GET /api/jobs/kinds`` (schemas and preset
  defaults, which the dashboard's forms are built from),
- :func:`config_schemas` and the queue's :func:`unit_collect.app.jobs.build_job_config`.

Adding a kind = a config model with a ``job`` literal, its presets, an entry point
``fn(cfg, out, *, resume) -> summary`` and one :class:`JobKind` line here (docs/architecture.md).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from training.config import (
    HEAD_PRESETS,
    POSE_PRESETS,
    PRESETS,
    ClassifyConfig,
    ConfigError,
    PoseConfig,
    PretrainConfig,
)
from training.policy.config import POLICY_PRESETS, PolicyConfig

#: ``fn(cfg, out, *, resume) -> summary``: what an entry point is.
EntryPoint = Callable[..., dict[str, Any]]


@dataclass(frozen=True)
class JobKind:
    """One training command: its config model, presets, representation need and entry point."""

    name: str
    title: str
    model: type[BaseModel]
    presets: Mapping[str, dict[str, Any]]
    needs_representation: bool
    #: ``"module:function"``, imported when the job runs (the modules import torch).
    entry_point: str

    @property
    def preset_names(self) -> tuple[str, ...]:
        return tuple(self.presets)

    @property
    def representation_required(self) -> bool:
        """Whether every config of this kind names a representation (the policy's does; a head's only
        with the ``unit`` backbone, which its config model checks)."""
        field = self.model.model_fields.get("representation")
        return field is not None and field.is_required()

    def load_entry_point(self) -> EntryPoint:
        """The function that runs a job of this kind (imports its module, and so torch)."""
        module, _, function = self.entry_point.partition(":")
        return getattr(importlib.import_module(module), function)

    def run(self, cfg: BaseModel, out: Path, *, resume: bool) -> dict[str, Any]:
        """Run the job in this process; returns its summary (see ``docs/training.md`` for its errors)."""
        return self.load_entry_point()(cfg, out, resume=resume)


JOB_KINDS: dict[str, JobKind] = {
    k.name: k
    for k in (
        JobKind(
            "pretrain",
            "Pretrain the UniT representation (VQGAN)",
            PretrainConfig,
            PRESETS,
            needs_representation=False,
            entry_point="training.pretrain:run_pretrain",
        ),
        JobKind(
            "pose",
            "Pose estimation head (3D / 6D)",
            PoseConfig,
            POSE_PRESETS,
            needs_representation=True,
            entry_point="training.pose:run_pose",
        ),
        JobKind(
            "classify",
            "Object classification head",
            ClassifyConfig,
            HEAD_PRESETS,
            needs_representation=True,
            entry_point="training.classify:run_classify",
        ),
        JobKind(
            "policy",
            "Diffusion policy with a frozen UniT encoder",
            PolicyConfig,
            POLICY_PRESETS,
            needs_representation=True,
            entry_point="training.policy.job:train_policy",
        ),
    )
}

#: Every preset name of any kind, in first-seen order (the API's ``preset`` choices).
ALL_PRESETS: tuple[str, ...] = tuple(dict.fromkeys(p for k in JOB_KINDS.values() for p in k.presets))


def job_kind(name: str) -> JobKind:
    """The kind called ``name``; :class:`~training.config.ConfigError` naming the choices otherwise."""
    kind = JOB_KINDS.get(name)
    if kind is None:
        raise ConfigError(f"unknown job kind {name!r}; choose one of {', '.join(JOB_KINDS)}")
    return kind


def config_schemas() -> dict[str, dict[str, Any]]:
    """JSON schema of each job config, keyed by kind (what the dashboard builds its forms from)."""
    return {k.name: k.model.model_json_schema() for k in JOB_KINDS.values()}
