"""The validated config of a queued job, resolved as the training CLI resolves it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel

from training.config import ConfigError, build_config, deep_merge
from training.kinds import job_kind

#: Config fields that name files: set by the job's own fields (checked names), never by a form's overrides.
PATH_FIELDS = (("data", "dataset"), ("representation",), ("other_dataset",))


def _field(data: Any, path: tuple[str, ...]) -> Any:
    """``data[path[0]][path[1]]...`` of nested mappings, or None where a level is missing."""
    for part in path:
        data = data.get(part) if isinstance(data, dict) else None
    return data


def config_paths(config: BaseModel) -> dict[str, Path]:
    """The files a job config names (``"data.dataset"``, ``"representation"``, ...), set ones only."""
    dumped = config.model_dump()
    found = {".".join(p): _field(dumped, p) for p in (*PATH_FIELDS, ("loss", "lpips_path"))}
    return {where: Path(value) for where, value in found.items() if value is not None}


def build_job_config(
    kind: str,
    *,
    dataset: Path,
    preset: str = "tiny",
    overrides: dict[str, Any] | None = None,
    representation: Path | None = None,
) -> BaseModel:
    """The validated config of a job: ``preset`` < ``overrides`` < the dataset and representation paths.

    Raises :class:`training.config.ConfigError` for an unknown kind or preset, a path inside
    ``overrides``, or a result that is not a valid config (the message lists every bad field).
    """
    spec = job_kind(kind)
    if preset not in spec.presets:
        raise ConfigError(f"unknown preset {preset!r} for {kind}; choose one of {', '.join(spec.presets)}")
    overrides = overrides or {}
    for path in PATH_FIELDS:
        if _field(overrides, path) is not None:
            raise ConfigError(f"config.{'.'.join(path)} is set by the job's dataset/representation fields")
    named = overrides.get("preset")
    if named is not None and named != preset:
        raise ConfigError(f"conflicting presets: preset {preset}, config.preset {named}")
    flags = deep_merge(
        {k: v for k, v in overrides.items() if k != "preset"}, {"data": {"dataset": str(dataset)}}
    )
    if representation is not None:
        flags["representation"] = str(representation)
    # The CLI's own resolution (preset < flags, the section defaults the preset leaves out): a job
    # launched here gets the config that `unit-collect train` would build from the same choices.
    return build_config(spec.model, preset=preset, presets=dict(spec.presets), flags=flags)
