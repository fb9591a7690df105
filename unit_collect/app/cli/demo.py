"""`unit-collect demo` (what `make demo` runs): the dashboard on the simulated rig, no hardware, no network.

Starts `unit-collect serve` with the simulated GelSight Mini and the simulated Motive on a data directory
in the current directory (``./data``, git-ignored), after writing a small simulated dataset there when it
holds none, and prints the URL to open.
"""

from __future__ import annotations

import socket
from pathlib import Path

import typer

DEMO_DATASET = "demo"


def _free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def ensure_demo_dataset(data: Path) -> Path | None:
    """Write a small simulated dataset into ``data/datasets/demo`` if ``data`` has no dataset yet."""
    datasets = data / "datasets"
    if datasets.is_dir() and any((p / "replay_buffer.zarr").is_dir() for p in datasets.iterdir()):
        return None
    from unit_collect.app.sim_dataset import write_sim_dataset

    target = datasets / DEMO_DATASET
    typer.echo(f"writing a small simulated dataset to {target} (first run only) ...")
    write_sim_dataset(target, objects=("ball", "usb_plug"), episodes=3, frames=20, seed=0)
    return target


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this module's commands to the root app and the bench group."""

    @app.command("demo")
    def demo(
        data: Path = typer.Option(Path("data"), "--data", help="Data directory (default ./data)."),
        port: int = typer.Option(8000, min=0, max=65535, help="API port; a free one when this is taken."),
        sim_render_size: str | None = typer.Option(None, help="Simulated Mini render size HxW (faster)."),
    ) -> None:
        """Start the dashboard with the simulated GelSight Mini and simulated Motive on ./data."""
        from unit_collect.app.cli.options import parse_size
        from unit_collect.app.cli.serve import run_server

        size = parse_size(sim_render_size)
        data.mkdir(parents=True, exist_ok=True)
        ensure_demo_dataset(data)
        if port and not (_free("127.0.0.1", port) and _free("127.0.0.1", port + 1)):
            typer.echo(f"port {port} (or {port + 1} for the 3D view) is taken: using free ports")
            port = 0
        run_server(
            data_dir=data,
            sensor="sim",
            mocap="sim",
            host="127.0.0.1",
            port=port,
            token=None,
            sim_render_size=size,
        )
