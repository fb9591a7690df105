"""The registry of job kinds (training.kinds) is the one list: the CLI's commands, the API's validation,
the config schemas and the dashboard's kinds are derived from it, so a kind added there appears everywhere."""

from __future__ import annotations

import typing
from pathlib import Path

import pytest
import typer
from training_helpers import run_cli
from typer.testing import CliRunner

from training.config import ConfigError, PretrainConfig, build_config
from training.kinds import ALL_PRESETS, JOB_KINDS, JobKind, config_schemas, job_kind
from unit_collect.app.cli.train import kind_command
from unit_collect.app.jobs import build_job_config


def test_every_kind_has_a_train_command_its_schema_and_an_entry_point() -> None:
    assert list(JOB_KINDS) == ["pretrain", "pose", "classify", "policy"]
    assert set(config_schemas()) == set(JOB_KINDS)
    for kind in JOB_KINDS.values():
        r = run_cli("train", kind.name, "--help")
        assert r.exit_code == 0, r.output
        for preset in kind.presets:  # the --preset choices are the kind's presets
            assert preset in r.output
        assert ("--representation" in r.output) == kind.needs_representation
        assert callable(kind.load_entry_point())
        assert config_schemas()[kind.name]["properties"]["job"]["default"] == kind.name
        for preset in kind.presets:  # every preset resolves into a valid config of the kind
            rep = Path("/rep") if kind.needs_representation else None
            assert build_job_config(kind.name, dataset=Path("/ds"), preset=preset, representation=rep)


def test_the_api_accepts_exactly_the_registrys_kinds_and_presets() -> None:
    from unit_collect.app.service.models import JobCreate

    kind_field = JobCreate.model_fields["kind"].annotation
    preset_field = JobCreate.model_fields["preset"].annotation
    assert set(typing.get_args(kind_field)) == set(JOB_KINDS)
    assert set(typing.get_args(preset_field)) == set(ALL_PRESETS)
    assert set(ALL_PRESETS) == {p for k in JOB_KINDS.values() for p in k.presets}


def test_unknown_kind_and_preset_are_refused_with_the_choices() -> None:
    with pytest.raises(ConfigError, match="unknown job kind 'nope'; choose one of pretrain, pose"):
        job_kind("nope")
    with pytest.raises(ConfigError, match="unknown preset 'small' for policy; choose one of paper, tiny"):
        build_job_config("policy", dataset=Path("/ds"), preset="small", representation=Path("/r"))


PROBE_CALLS: list[tuple] = []


def probe_entry(cfg, out, *, resume):
    """The entry point of the probe kind below (``module:function`` like the real ones)."""
    PROBE_CALLS.append((cfg, out, resume))
    return {"steps": cfg.trainer.steps, "final": {"x": 1.0}}


def test_a_new_kind_gets_a_working_command_from_its_registry_entry(tmp_path: Path) -> None:
    """A kind with no CLI shortcuts of its own: the generic command resolves its config from its model
    and presets, takes --set for every field, and runs its entry point."""
    kind = JobKind(
        "probe",
        "A probe kind",
        PretrainConfig,
        {"tiny": build_config(PretrainConfig, preset="tiny", flags={"data": {"dataset": "-"}}).model_dump()},
        needs_representation=False,
        entry_point=f"{__name__}:probe_entry",
    )
    app = typer.Typer()
    app.command("probe")(kind_command(kind))
    app.command("other")(lambda: None)  # two commands: typer keeps the name on the command line
    out = tmp_path / "run"
    r = CliRunner().invoke(
        app, ["probe", str(tmp_path), "--out", str(out), "--preset", "tiny", "--set", "trainer.steps=7"]
    )
    assert r.exit_code == 0, r.output
    cfg, got_out, resume = PROBE_CALLS[-1]
    assert cfg.trainer.steps == 7 and cfg.data.dataset == tmp_path.absolute() and got_out == out
    assert resume is False and '"steps": 7' in r.output
    refused = CliRunner().invoke(app, ["probe", str(tmp_path), "--out", str(out), "--preset", "small"])
    assert refused.exit_code == 2 and "small" in refused.output  # not one of the kind's presets
