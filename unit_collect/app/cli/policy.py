"""`unit-collect train policy` and `unit-collect bench policy`, registered by
:mod:`unit_collect.app.cli.train`.

Same conventions as the other training commands (config resolution, exit codes 0/1/2/3, --resume,
--nproc-per-node): the commands reuse that module's public pieces (``job_command``, ``JobOptions``,
``relaunch_under_torchrun``, ``run_job``, the shared options) rather than repeating them, and
are built inside :func:`register` so that importing this module never imports the CLI package first.
"""

# No `from __future__ import annotations`: typer must see the option types of commands built in register().
from enum import Enum
from pathlib import Path
from typing import Any

import typer


class PolicyPreset(str, Enum):
    paper = "paper"
    tiny = "tiny"


def register(train_app: typer.Typer) -> None:
    """Add `policy` to the `train` command group."""
    from unit_collect.app.cli import train as common

    @common.job_command
    def policy(
        dataset: Path = typer.Argument(
            ...,
            help="Episode store: UniT policy layout (cam_*, tactile_*_image, qpos, "
            "action) or ours (tactile_image, 6Dpose).",
        ),
        representation: Path = typer.Option(
            ..., "--representation", help="Pretraining run dir or checkpoint."
        ),
        out: Path = common.OUT_OPTION,
        preset: PolicyPreset | None = typer.Option(
            None, "--preset", help="paper (default), or tiny (CPU tests); on --resume: the saved one."
        ),
        tiny: bool = typer.Option(False, "--tiny", help="Shorthand for --preset tiny."),
        eval_every: int | None = typer.Option(
            None, "--eval-every", min=1, help="Epochs between held-out evaluations."
        ),
        *,
        job: common.JobOptions,
    ) -> None:
        """Train a diffusion policy on the frozen UniT encoder; action MSE on held-out episodes."""
        common.relaunch_under_torchrun(job)
        from training.policy.config import POLICY_PRESETS, PolicyConfig
        from training.policy.job import train_policy

        flags: dict[str, Any] = {
            "data": {"dataset": common.path_arg(dataset)},
            "representation": common.path_arg(representation),
        }
        if eval_every is not None:
            flags["eval_every"] = eval_every
        if tiny and preset is not None and preset.value != "tiny":
            typer.echo(
                f"error: --tiny means --preset tiny; it conflicts with --preset {preset.value}", err=True
            )
            raise typer.Exit(common.EXIT_USAGE)
        preset_name = "tiny" if tiny else (None if preset is None else preset.value)
        common.run_job(
            train_policy,
            PolicyConfig,
            preset=preset_name,
            presets=POLICY_PRESETS,
            out=out,
            job=job,
            flags=flags,
        )

    train_app.command("policy")(policy)


def register_bench(bench: typer.Typer) -> None:
    """Add `policy` to the `bench` command group."""
    from unit_collect.app.cli import train as common

    def bench_policy_command(
        presets: list[str] = typer.Option(
            ["tiny", "paper"], "--preset", help="Presets to measure (repeatable)."
        ),
        device: common.DeviceName = typer.Option(
            common.DeviceName.auto, "--device", help="cpu, cuda or auto."
        ),
        steps: int = typer.Option(
            3, "--steps", min=1, help="Timed steps per measurement (after one warm-up)."
        ),
        batch_size: int | None = typer.Option(
            None, "--batch-size", min=1, help="Batch (default: 32/8 CPU, 64 GPU)."
        ),
        cameras: int = typer.Option(1, "--cameras", min=0, help="Camera keys (the UniT tasks use 4)."),
        threads: int | None = typer.Option(
            None, "--threads", min=1, help="torch CPU threads (default: torch's)."
        ),
        as_json: bool = typer.Option(False, "--json", help="Print JSON."),
    ) -> None:
        """Diffusion-policy training steps/s and DDIM inference latency per preset."""
        import json

        from training.config import ConfigError
        from training.policy.bench import bench_policy, format_rows

        try:
            rows = bench_policy(
                presets,
                device=device.value,
                steps=steps,
                batch_size=batch_size,
                n_cameras=cameras,
                threads=threads,
            )
        except ConfigError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(common.EXIT_USAGE) from None
        typer.echo(json.dumps([r.model_dump() for r in rows], indent=2) if as_json else format_rows(rows))

    bench.command("policy")(bench_policy_command)
