"""`unit-collect serve` (the dashboard) and `unit-collect bench dashboard`."""

from __future__ import annotations

import json
import secrets
from pathlib import Path
from typing import Any

import typer

from unit_collect.app.cli.options import parse_size
from unit_collect.app.cli.submit import CONFIG_HELP, ExecutorName


def run_server(*, host: str, token: str | None, **fields: Any) -> None:
    """Validate the settings, print the URL (and the token), and serve until Ctrl-C.

    ``fields`` are the other :class:`~unit_collect.app.service.settings.ServiceSettings` fields (``data_dir``,
    ``sensor``, ``mocap``, ``port``, ``viewer``, ``gpus``, ``sim_render_size`` ...); those not given come
    from the ``UNIT_COLLECT_*`` environment or the defaults. A token is generated when ``host`` is not
    loopback and none was given.
    """
    import socket

    import uvicorn

    from hardware.priority import device_nice, raise_priority
    from unit_collect.app.jobs.executor import ExecutorError
    from unit_collect.app.jobs.settings import load_settings, make_executor
    from unit_collect.app.service.app import create_app
    from unit_collect.app.service.datasets import DataDirError, check_data_dir
    from unit_collect.app.service.logs import limit_repeats
    from unit_collect.app.service.settings import ServiceSettings, UnsafeSettings, is_loopback

    limit_repeats()
    if token is None and not is_loopback(host):
        token = secrets.token_urlsafe(24)
        typer.echo(f"binding {host}: generated access token {token}")
    try:
        settings = ServiceSettings(host=host, token=token, **fields)
        nice = device_nice()  # a bad UNIT_COLLECT_DEVICE_NICE is an error before anything starts
    except (UnsafeSettings, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    try:
        check_data_dir(settings.data_dir, settings.datasets_dir)  # before anything is created in it
        # The executor's config, checked before anything listens (the app builds its own from it).
        make_executor(settings.executor, load_settings(settings.executor_config), slots=settings.slots)
    except (DataDirError, ExecutorError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    port = settings.port
    # Bind first so that port 0 resolves to a real port before the URL is printed.
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        typer.echo(f"error: cannot listen on {host}:{port}: {exc}", err=True)
        raise typer.Exit(2) from exc
    actual_port = sock.getsockname()[1]
    if settings.viewer_port is None and port == 0:
        settings = settings.model_copy(update={"viewer_port": 0})
    settings = settings.model_copy(update={"port": actual_port})
    query = f"?token={settings.token}" if settings.token else ""
    if host in ("0.0.0.0", "::"):  # every interface: print one a colleague can open, and the local one
        typer.echo(f"UniT Collect dashboard: http://{network_address()}:{actual_port}/{query}", color=False)
        typer.echo(f"on this machine: http://127.0.0.1:{actual_port}/{query}", color=False)
    else:
        shown = f"[{host}]" if ":" in host else host
        typer.echo(f"UniT Collect dashboard: http://{shown}:{actual_port}/{query}", color=False)
    typer.echo(f"data directory: {settings.data_dir.resolve()}")
    # A bounded graceful shutdown: open streams (MJPEG, WebSockets) never hold a Ctrl-C/SIGTERM for
    # long; the lifespan still stops the recorder (the episode is committed) after it.
    if settings.sensor != "none" or settings.mocap != "none":
        # This process runs the rig: every thread it starts from here on (hardware.priority).
        raise_priority(nice)
    config = uvicorn.Config(
        create_app(settings), log_level="warning", lifespan="on", timeout_graceful_shutdown=3
    )
    server = uvicorn.Server(config)
    server.run(sockets=[sock])


def network_address() -> str:
    """An address of this machine that other machines can reach: the interface of the default route
    (found without sending anything), else the host name."""
    import socket

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect(("192.0.2.1", 9))  # TEST-NET-1: a UDP connect only picks the route, sends nothing
        address = probe.getsockname()[0]
    except OSError:
        address = ""
    finally:
        probe.close()
    if address and not address.startswith("127.") and address != "0.0.0.0":
        return address
    return socket.gethostname()


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this module's commands to the root app and the bench group."""

    @app.command("serve")
    def serve(
        data: Path = typer.Option(Path("data"), "--data", help="Data directory (datasets, runs, job queue)."),
        sensor: str = typer.Option("sim", help="sim | sim:OBJECT | gelsight[:SERIAL] | video:PATH | none."),
        mocap: str = typer.Option("sim", help="sim | none | natnet://HOST[:PORT][?multicast=1]."),
        host: str = typer.Option("127.0.0.1", help="Interface to bind; not loopback needs a token."),
        port: int = typer.Option(8000, min=0, max=65535, help="API port (0: any free port)."),
        token: str | None = typer.Option(
            None,
            envvar="UNIT_COLLECT_TOKEN",
            help="Access token (generated when binding a public interface).",
        ),
        viewer: bool = typer.Option(True, "--viewer/--no-viewer", help="Start the viser 3D viewer."),
        viewer_port: int | None = typer.Option(None, help="viser port (default: API port + 1)."),
        job_slots: int = typer.Option(1, min=1, help="Training jobs at once (one per GPU)."),
        gpu: list[str] = typer.Option([], "--gpu", help="GPU id for a job slot (repeat: one slot each)."),
        sim_render_size: str | None = typer.Option(
            None, help="Simulated Mini render size HxW, e.g. 120x160 (faster than 240x320 on a busy CPU)."
        ),
        sim_mocap_rate: float = typer.Option(
            120.0, min=1.0, max=360.0, help="Camera rate of the simulated Motive (Hz; --mocap sim)."
        ),
        weights_dir: Path | None = typer.Option(
            None, help="Folder of model files job forms may name (default DATA/weights)."
        ),
        executor: ExecutorName = typer.Option(
            ExecutorName.local,
            envvar="UNIT_COLLECT_EXECUTOR",
            help="Where training jobs run: local (subprocesses) or slurm (docs/cluster.md).",
        ),
        executor_config: Path | None = typer.Option(
            None,
            envvar="UNIT_COLLECT_EXECUTOR_CONFIG",
            help=CONFIG_HELP,
        ),
    ) -> None:
        """Start the dashboard: REST API, live view, 3D viewer and the training job queue."""
        run_server(
            data_dir=data,
            sensor=sensor,
            mocap=mocap,
            host=host,
            port=port,
            token=token,
            viewer=viewer,
            viewer_port=viewer_port,
            job_slots=job_slots,
            gpus=gpu,
            sim_render_size=parse_size(sim_render_size),
            sim_mocap_rate_hz=sim_mocap_rate,
            **({"weights_dir": weights_dir} if weights_dir is not None else {}),
            executor=executor.value,
            executor_config=executor_config,
        )

    @bench.command("dashboard")
    def bench_dashboard(
        duration: float = typer.Option(10.0, min=2.0, help="Seconds of each measurement."),
        viewers: int = typer.Option(5, min=0, help="Browser-like WebSocket viewers during the load test."),
        out: Path | None = typer.Option(None, help="Write the figures as JSON here."),
        sim_render_size: str | None = typer.Option(None, help="Simulated Mini render size HxW (see serve)."),
        record_minutes: float = typer.Option(
            0.0, min=0.0, help="Instead: record this long with Chromium on Collect (3D view) and a tiny job."
        ),
        capture: str = typer.Option("process", help="With --record-minutes: process, thread or both."),
        hogs: int = typer.Option(0, min=0, help="With --record-minutes: busy-loop processes meanwhile."),
        train: bool = typer.Option(True, help="With --record-minutes: run a tiny pretraining job meanwhile."),
        viewer_cpu: bool = typer.Option(
            True, "--viewer-cpu/--no-viewer-cpu", help="Measure the 3D view's CPU."
        ),
        demo: bool = typer.Option(
            True, "--demo/--no-demo", help="Time `unit-collect demo` to a usable page."
        ),
    ) -> None:
        """Live-view latency in Chromium, API p99 while recording + training with N viewers, the 3D view's
        browser CPU (on demand vs every frame) and the time from `unit-collect demo` to a usable page; or
        (with --record-minutes) the frames a long dashboard recording loses under that load."""
        from unit_collect.app.service.bench import run_capture_under_load, run_dashboard_bench

        if record_minutes > 0:
            modes = {"process": ["process"], "thread": ["thread"], "both": ["process", "thread"]}.get(capture)
            if modes is None:
                raise typer.BadParameter(
                    f"{capture!r} is not one of process, thread, both", param_hint="--capture"
                )
            args = ["--sensor", "sim", "--mocap", "sim"]
            if sim_render_size:
                parse_size(sim_render_size)
                args += ["--sim-render-size", sim_render_size]
            runs = []
            for mode in modes:
                run = run_capture_under_load(
                    minutes=record_minutes, capture=mode, hogs=hogs, train=train, server_args=args
                )
                typer.echo(run.report())
                runs.append(run.model_dump())
            if out is not None:
                out.write_text(json.dumps(runs, indent=2))
            return

        args = ["--sensor", "sim", "--mocap", "sim", "--no-viewer"]
        if sim_render_size:
            parse_size(sim_render_size)
            args += ["--sim-render-size", sim_render_size]
        result = run_dashboard_bench(
            duration_s=duration, n_viewers=viewers, server_args=args, viewer_cpu=viewer_cpu, demo=demo
        )
        typer.echo(result.report())
        if out is not None:
            out.write_text(result.model_dump_json(indent=2))
