"""The diffusion policy's command-line words (`unit-collect train policy`) and `unit-collect bench policy`.

`train policy` itself is built from its kind in :data:`training.kinds.JOB_KINDS` by
:mod:`unit_collect.app.cli.train` (the same options, config resolution, exit codes 0/1/2/3, --resume,
--nproc-per-node as every job); :data:`SHORTCUTS` adds its own flags (``--tiny``, ``--eval-every``).
"""

# No `from __future__ import annotations`: typer must see the option types of register_bench()'s command.
from typing import Any

import typer

from training.launch import EXIT_USAGE
from unit_collect.app.cli.job_runner import DeviceName, Shortcuts


def _flags(values: dict[str, Any]) -> dict[str, Any]:
    return {} if values["eval_every"] is None else {"eval_every": values["eval_every"]}


def _preset(values: dict[str, Any], preset: str | None) -> str | None:
    if not values["tiny"]:
        return preset
    if preset is not None and preset != "tiny":
        raise ValueError(f"--tiny means --preset tiny; it conflicts with --preset {preset}")
    return "tiny"


SHORTCUTS = Shortcuts(
    help="Train a diffusion policy on the frozen UniT encoder; action MSE on held-out episodes.",
    dataset_help="Episode store: UniT policy layout (cam_*, tactile_*_image, qpos, action) or ours "
    "(tactile_image, 6Dpose).",
    parameters=(
        ("tiny", bool, typer.Option(False, "--tiny", help="Shorthand for --preset tiny.")),
        (
            "eval_every",
            int | None,
            typer.Option(None, "--eval-every", min=1, help="Epochs between held-out evaluations."),
        ),
    ),
    flags=_flags,
    preset=_preset,
)


def register_bench(bench: typer.Typer) -> None:
    """Add `policy` to the `bench` command group."""

    def bench_policy_command(
        presets: list[str] = typer.Option(
            ["tiny", "paper"], "--preset", help="Presets to measure (repeatable)."
        ),
        device: DeviceName = typer.Option(DeviceName.auto, "--device", help="cpu, cuda or auto."),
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
            raise typer.Exit(EXIT_USAGE) from None
        typer.echo(json.dumps([r.model_dump() for r in rows], indent=2) if as_json else format_rows(rows))

    bench.command("policy")(bench_policy_command)
