"""`unit-collect bench science`: the UniT paper's protocol end to end on simulated data."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import typer


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``bench science`` to the bench group."""

    @bench.command("science")
    def bench_science(
        out: Path = typer.Option(
            None,
            "--out",
            help="Work folder (data, runs, report); default bench-science-SCALE. Re-running "
            "with the same folder reuses its stores and finished runs.",
        ),
        quick: bool = typer.Option(
            False, "--quick", help="Quick mode (~10 min on 2 cores): one pose object, one seed."
        ),
        smoke: bool = typer.Option(
            False,
            "--smoke",
            help="The test suite's pipeline check (~2-3 min on 1 core): too small for any claim "
            "but 'UniT-frozen beats the constant'.",
        ),
        preset: str = typer.Option(
            "cpu", "--preset", help="Preset of every job: cpu (default), paper (GPU), small, tiny."
        ),
        device: str = typer.Option("cpu", "--device", help="cpu, cuda or auto."),
        seeds: str = typer.Option(
            None, "--seeds", help="Comma-separated seeds of the pose heads (default: the scale's)."
        ),
        jobs: int = typer.Option(2, "--jobs", min=1, max=64, help="Training subprocesses at once."),
        threads: int = typer.Option(1, "--threads", min=1, max=256, help="torch threads per training job."),
        report_only: bool = typer.Option(
            False,
            "--report-only",
            help="Run nothing: report the finished runs of --out (a partial benchmark).",
        ),
        figures: Path = typer.Option(
            None, "--figures", help="Also copy the two PNGs into this folder (e.g. docs/img)."
        ),
    ) -> None:
        """Pretrain UniT (VQ, w/o VQ) on the simulated ball, then 3D/6D pose of other objects with frozen
        UniT, no-VQ, cnn-scratch and resnet34-scratch against the constant baseline, and reconstruction
        L1 on contact regions against the mean frame; prints the paper's table beside ours (full mode by
        default; --quick, --smoke)."""
        from pydantic import ValidationError

        from training.config import PRESETS
        from unit_collect.app.cli.errors import fail, validation_message
        from unit_collect.app.science.bench import BenchOptions, run_bench
        from unit_collect.app.science.scales import SCALES

        if quick and smoke:
            raise fail("--quick and --smoke: choose one")
        name = "smoke" if smoke else "quick" if quick else "full"
        if preset not in PRESETS:
            raise fail(f"--preset {preset!r}: choose one of {', '.join(PRESETS)}")
        try:
            seed_list = [int(s) for s in seeds.split(",") if s.strip()] if seeds else None
        except ValueError:
            raise fail(f"--seeds {seeds!r}: comma-separated integers, e.g. 0,1,2") from None
        try:
            opts = BenchOptions(
                out=out or Path(f"bench-science-{name}"),
                preset=preset,
                device=device,
                jobs=jobs,
                threads=threads,
                seeds=seed_list,
            )
        except ValidationError as exc:
            raise fail(validation_message(exc)) from None
        try:
            results = run_bench(SCALES[name], opts, report_only=report_only)
        except (FileNotFoundError, RuntimeError) as exc:
            raise fail(str(exc), 1) from None
        typer.echo((opts.out / "table.md").read_text())
        if figures is not None:
            figures.mkdir(parents=True, exist_ok=True)
            for png in ("recon_grid.png", "pose_bars.png"):
                if (opts.out / png).is_file():
                    shutil.copyfile(opts.out / png, figures / f"science_{name}_{png}")
        typer.echo(json.dumps({"results": str(opts.out / "results.json"), "failed": results["failed"]}))
