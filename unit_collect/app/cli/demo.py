"""`unit-collect demo` (what `make demo` runs): the dashboard on the simulated rig, no hardware, no network.

Starts `unit-collect serve` with the simulated GelSight Mini and the simulated Motive on a data directory
in the current directory (``./data``, git-ignored) and prints the URL at once. The first time, a small
simulated dataset (``datasets/demo``, for reviewing, splitting and training) is rendered meanwhile by a
background process: rendering takes a minute or two on a laptop's CPU, so the page does not wait for
it. It is written into a hidden ``datasets/.demo-partial`` and moved to ``datasets/demo`` when complete
(a half-written store is never listed); its progress is in ``DATA_DIR/.progress/demo-dataset.json``,
which the page shows as a progress line. Recording works at once: the rig records into its own dataset
(``default``), which takes this rig's frames; the demo dataset has a ``label`` key the rig does not write.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import typer

DEMO_DATASET = "demo"
DEMO_OBJECTS = ("ball", "usb_plug")
DEMO_EPISODES = 3  # per object
DEMO_FRAMES = 20
PROGRESS_FILE = "demo-dataset.json"


def _free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def needs_demo_dataset(data: Path) -> bool:
    """True when the demo dataset should be written: ``data`` holds no dataset but the rig's own
    (``default``, made at the first start), or an earlier demo was stopped before it finished writing."""
    datasets = data / "datasets"
    if (datasets / DEMO_DATASET).exists():
        return False
    if (data / ".progress" / PROGRESS_FILE).exists():
        return True
    others = (
        [p for p in datasets.iterdir() if (p / "replay_buffer.zarr").is_dir()] if datasets.is_dir() else []
    )
    return all(p.name == "default" for p in others)


def _progress(data: Path, done: int, total: int, detail: str = "") -> None:
    folder = data / ".progress"
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".{PROGRESS_FILE}.tmp"
    tmp.write_text(
        json.dumps({"title": "Writing the demo dataset", "done": done, "total": total, "detail": detail})
    )
    os.replace(tmp, folder / PROGRESS_FILE)


def write_demo_dataset(data: Path) -> Path:
    """Render the demo dataset episode by episode into ``DATA_DIR/datasets/.demo-partial``, reporting
    progress, then move it to ``DATA_DIR/datasets/demo``. Run by `unit-collect demo`'s background process."""
    from unit_collect.app.sim_dataset import write_sim_dataset

    partial = data / "datasets" / ".demo-partial"  # hidden: never listed as a dataset while written
    target = data / "datasets" / DEMO_DATASET
    shutil.rmtree(partial, ignore_errors=True)  # what an interrupted first run left
    total = len(DEMO_OBJECTS) * DEMO_EPISODES
    done = 0
    _progress(data, done, total, "starting the simulator")
    for _ in range(DEMO_EPISODES):
        for obj in DEMO_OBJECTS:
            write_sim_dataset(
                partial, objects=(obj,), episodes=1, frames=DEMO_FRAMES, seed=0, append=done > 0
            )
            done += 1
            _progress(data, done, total, f"episode {done} of {total} ({obj})")
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(partial, target)
    (data / ".progress" / PROGRESS_FILE).unlink(missing_ok=True)
    return target


def start_demo_dataset(data: Path) -> subprocess.Popen | None:
    """Start the background process that writes the demo dataset, when ``data`` has no dataset yet."""
    if not needs_demo_dataset(data):
        return None
    typer.echo(f"writing a small simulated dataset to {data / 'datasets' / DEMO_DATASET} in the background")
    _progress(data, 0, len(DEMO_OBJECTS) * DEMO_EPISODES, "starting")
    code = "import sys; from unit_collect.app.cli.demo import main_writer; main_writer(sys.argv[1])"
    log = open(data / ".progress" / "demo-dataset.log", "w")  # noqa: SIM115 (the child owns it)
    return subprocess.Popen(
        [sys.executable, "-c", code, str(data)], stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )


def main_writer(data: str) -> None:
    """Entry of the background process: write the demo dataset; on failure say so in the progress file."""
    path = Path(data)
    try:
        write_demo_dataset(path)
    except Exception as exc:
        _progress(
            path, 0, 1, f"failed: {type(exc).__name__}: {exc} (see {path / '.progress'}/demo-dataset.log)"
        )
        raise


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
        writer = start_demo_dataset(data)
        if port and not (_free("127.0.0.1", port) and _free("127.0.0.1", port + 1)):
            typer.echo(f"port {port} (or {port + 1} for the 3D view) is taken: using free ports")
            port = 0
        try:
            run_server(
                data_dir=data,
                sensor="sim",
                mocap="sim",
                host="127.0.0.1",
                port=port,
                token=None,
                sim_render_size=size,
            )
        finally:
            if writer is not None and writer.poll() is None:
                writer.terminate()  # the next demo starts it again
