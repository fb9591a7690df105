"""`unit-collect train policy` and `unit-collect bench policy`, registered by :mod:`unit_collect.cli.train`.

Same conventions as the other training commands (config resolution, exit codes 0/1/2/3, --resume,
--nproc-per-node): the commands reuse that module's options and helpers rather than repeating them, and
are built inside :func:`register` so that importing this module never imports the CLI package first.
"""

# No `from __future__ import annotations`: typer must see the option types of commands built in register().
import os
from enum import Enum
from pathlib import Path
from typing import Any

import typer


class PolicyPreset(str, Enum):
    paper = "paper"
    tiny = "tiny"


def register(train_app: typer.Typer) -> None:
    """Add `policy` to the `train` command group."""
    from unit_collect.cli import train as common

    def policy(
        dataset: Path = typer.Argument(
            ...,
            help="Episode store: UniT policy layout (cam_*, tactile_*_image, qpos, "
            "action) or ours (tactile_image, 6Dpose).",
        ),
        representation: Path = typer.Option(
            ..., "--representation", help="Pretraining run dir or checkpoint."
        ),
        out: Path = common._OUT,
        preset: PolicyPreset = typer.Option(
            PolicyPreset.paper, "--preset", help="paper, or tiny (CPU tests)."
        ),
        tiny: bool = typer.Option(False, "--tiny", help="Shorthand for --preset tiny."),
        epochs: int | None = common._EPOCHS,
        steps: int | None = common._STEPS,
        batch_size: int | None = common._BATCH,
        device: common.DeviceName | None = common._DEVICE,
        resume: bool = common._RESUME,
        config: Path | None = common._CONFIG,
        set_: list[str] | None = common._SET,
        seed: int | None = common._SEED,
        num_workers: int | None = common._WORKERS,
        eval_every: int | None = typer.Option(
            None, "--eval-every", min=1, help="Epochs between held-out evaluations."
        ),
        nproc_per_node: int | None = common._NPROC,
    ) -> None:
        """Train a diffusion policy on the frozen UniT encoder; action MSE on held-out episodes."""
        if nproc_per_node and "LOCAL_RANK" not in os.environ:
            common._relaunch_torchrun(nproc_per_node)
        from training.policy.config import POLICY_PRESETS, PolicyConfig
        from training.policy.job import train_policy

        flags: dict[str, Any] = {"data": {"dataset": str(dataset)}, "representation": str(representation)}
        trainer = common._trainer_flags(epochs, steps, batch_size, device, seed, num_workers)
        if trainer:
            flags["trainer"] = trainer
        if eval_every is not None:
            flags["eval_every"] = eval_every
        cfg = common._resolve(
            PolicyConfig,
            preset="tiny" if tiny else preset.value,
            presets=POLICY_PRESETS,
            out=out,
            resume=resume,
            file=config,
            flags=flags,
            overrides=set_,
        )
        common._run(train_policy, cfg, out, resume)

    train_app.command("policy")(policy)


def register_bench(bench: typer.Typer) -> None:
    """Add `policy` to the `bench` command group."""
    from unit_collect.cli import train as common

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

        from training.policy.bench import bench_policy, format_rows

        rows = bench_policy(
            presets,
            device=device.value,
            steps=steps,
            batch_size=batch_size,
            n_cameras=cameras,
            threads=threads,
        )
        typer.echo(json.dumps([r.model_dump() for r in rows], indent=2) if as_json else format_rows(rows))

    bench.command("policy")(bench_policy_command)
