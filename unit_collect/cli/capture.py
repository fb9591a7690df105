"""`unit-collect` commands: capture (`record`, `devices`, `sim-motive`, `bench capture`).

``record`` drives :class:`unit_collect.recorder.Recorder` headless: it opens the sensor and the mocap
source named on the command line, records one episode into a dataset (created if missing, appended to
otherwise), prints a health line every ``--health-every`` seconds and ends the episode cleanly on
Ctrl-C (SIGINT) or SIGTERM. With ``--sensor sim --mocap sim`` the simulated Mini and the simulated
Motive share one :class:`hardware.sim.Scenario`, so the recorded poses can be checked against the truth
(``data/true_6Dpose``). See docs/recording.md.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import typer


def _body(name: str) -> str | None:
    """``--sensor-body none`` selects single-rigid-body mode (the object's world pose)."""
    return None if name.strip().lower() in ("", "none") else name


@contextlib.contextmanager
def _stop_on_signals(event: threading.Event) -> Iterator[None]:
    """Set ``event`` on SIGINT/SIGTERM for the duration of the block (restoring the old handlers)."""

    def handler(signum: int, _frame: Any) -> None:
        event.set()
        event.signame = signal.Signals(signum).name  # type: ignore[attr-defined]

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this module's commands to the root app and the bench group."""

    @app.command("record")
    def record(
        dataset: Path = typer.Argument(
            ..., help="Dataset directory; created if missing, appended to if not."
        ),
        object_name: str = typer.Option(..., "--object", help="Name of the object pressed on the sensor."),
        duration: float = typer.Option(..., "--duration", min=0.1, help="Episode length in seconds."),
        sensor: str = typer.Option("sim", help="sim | sim:OBJECT | gelsight[:SERIAL] | video:PATH"),
        mocap: str = typer.Option("sim", help="sim | none | natnet://HOST[:PORT][?multicast=1]"),
        sensor_body: str = typer.Option("sensor", help="Rigid body of the sensor ('none': world poses)."),
        object_body: str = typer.Option("usb_plug", help="Rigid body of the object."),
        rate: float = typer.Option(10.0, min=0.1, help="Recording rate (Hz), at most the sensor's."),
        countdown: float = typer.Option(0.0, min=0.0, help="Seconds of countdown before recording."),
        seed: int = typer.Option(0, min=0, help="Seed of the simulated scenario (sim only)."),
        motion: str = typer.Option("pose", help="Simulated motion: press|roll|slide|twist|random|pose."),
        mocap_rate: float = typer.Option(120.0, help="Camera rate of the simulated Motive (Hz)."),
        latency_offset: float = typer.Option(0.0, help="Added to frame times before the pose lookup (s)."),
        max_gap: float = typer.Option(0.05, help="Longest mocap gap that is interpolated (s)."),
        target_minutes: float = typer.Option(20.0, help="Minutes wanted for this object (health line)."),
        operator: str | None = typer.Option(None, help="Who records (episode metadata)."),
        session: str | None = typer.Option(None, help="Session id (episode metadata)."),
        notes: str = typer.Option("", help="Free-text notes (episode metadata)."),
        health_every: float = typer.Option(1.0, min=0.1, help="Seconds between health lines."),
    ) -> None:
        """Record one episode of tactile frames with time-aligned mocap poses into DATASET."""
        from pydantic import ValidationError

        from hardware.errors import HardwareError
        from unit_collect.recorder import Recorder, RecorderConfig, open_rig
        from unit_collect.store import EpisodeMeta, EpisodeStore

        try:
            config = RecorderConfig(
                rate_hz=rate,
                countdown_s=countdown,
                max_gap_s=max_gap,
                latency_offset_s=latency_offset,
                sensor_body=_body(sensor_body),
                object_body=object_body,
                target_minutes=target_minutes,
            )
        except ValidationError as e:
            raise typer.BadParameter(str(e)) from e
        try:
            rig = open_rig(
                sensor,
                mocap,
                object_name=object_name,
                sensor_body=config.sensor_body,
                object_body=object_body,
                seed=seed,
                motion=motion,
                mocap_rate_hz=mocap_rate,
            )
        except (ValueError, KeyError, HardwareError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from e
        stop = threading.Event()
        with EpisodeStore.create(dataset, exist_ok=True) as store, _stop_on_signals(stop):
            try:
                recorder = Recorder(store, rig.sensor, rig.mocap, config).connect()
            except (ValueError, HardwareError) as e:
                typer.echo(f"error: {e}", err=True)
                raise typer.Exit(2) from e
            with recorder:
                info = rig.sensor.info
                meta = EpisodeMeta(
                    object=object_name,
                    sensor_serial=info.serial,
                    crop_profile=info.crop,
                    operator=operator,
                    session=session,
                    notes=notes,
                    camera=info.settings,
                    extra={"sensor": sensor, "mocap": mocap, "recorder": config.model_dump(mode="json")}
                    | ({"scenario": rig.scenario.config.model_dump(mode="json")} if rig.scenario else {}),
                )
                recorder.start_episode(meta, duration_s=duration)
                typer.echo(f"recording {object_name!r} for {duration:g} s into {store.path} (Ctrl-C ends it)")
                next_line = time.monotonic() + health_every
                while not recorder.wait(0.05):
                    if stop.is_set():
                        recorder.stop(reason=f"interrupted ({getattr(stop, 'signame', 'signal')})")
                        break
                    if time.monotonic() >= next_line:
                        typer.echo(recorder.status().line())
                        next_line += health_every
                result = recorder.last_result
        if result is None or result.index is None:
            typer.echo("no episode was committed")
            raise typer.Exit(1)
        tags = f", tags {', '.join(result.tags)}" if result.tags else ""
        typer.echo(
            f"episode {result.index} committed: {result.frames} frames, {result.duration_s:.1f} s "
            f"({result.reason}{tags})"
        )

    @app.command("devices")
    def devices(
        natnet: str | None = typer.Option(None, "--natnet", help="Test a NatNet server at HOST[:PORT]."),
        timeout: float = typer.Option(2.0, min=0.1, help="Seconds to wait for the NatNet server."),
    ) -> None:
        """List the tactile sensors found here and (with --natnet) test a Motive server."""
        from hardware.sensor import find_sensors

        for info in find_sensors():
            where = f" at {info.device}" if info.device else ""
            typer.echo(f"sensor  {info.spec:28s} {info.name}{where}")
        if natnet is None:
            return
        from hardware.errors import HardwareError
        from hardware.natnet.client import probe_natnet

        host, _, port = natnet.removeprefix("natnet://").partition(":")
        try:
            report = probe_natnet(host, int(port) if port else 1510, timeout_s=timeout)
        except (HardwareError, OSError, ValueError) as e:
            typer.echo(f"natnet  {natnet}: {e}", err=True)
            raise typer.Exit(1) from e
        typer.echo(f"natnet  {natnet}: {report}")

    @app.command("sim-motive")
    def sim_motive(
        host: str = typer.Option("127.0.0.1", help="Interface address to serve on."),
        command_port: int = typer.Option(1510, help="NatNet command port (0: any free port)."),
        data_port: int = typer.Option(1511, help="NatNet data port (0: any free port)."),
        rate: float = typer.Option(120.0, help="Camera frame rate (Hz, up to 360)."),
        multicast: bool = typer.Option(False, "--multicast", help="Stream to the multicast group."),
        object_name: str = typer.Option("usb_plug", "--object", help="Simulated object."),
        seed: int = typer.Option(0, min=0, help="Seed of the trajectory and of the faults."),
        motion: str = typer.Option("pose", help="press|roll|slide|twist|random|pose"),
        sensor_body: str = typer.Option("sensor", help="Rigid body name of the sensor."),
        object_body: str = typer.Option("usb_plug", help="Rigid body name of the object."),
        start_time: float | None = typer.Option(None, help="Scenario start (host epoch s); default now."),
        jitter_ms: float = typer.Option(0.0, help="Extra random delay before each send (ms)."),
        dropout_prob: float = typer.Option(0.0, help="Per frame and body: probability a drop-out starts."),
        loss_prob: float = typer.Option(0.0, help="Per frame: probability the packet is not sent."),
    ) -> None:
        """Run a simulated Motive (NatNet 4.1 server) until Ctrl-C."""
        from pydantic import ValidationError

        from hardware.natnet.sim_motive import SimMotiveConfig, run_sim_motive

        try:
            config = SimMotiveConfig(
                host=host,
                command_port=command_port,
                data_port=data_port,
                rate_hz=rate,
                multicast=multicast,
                object=object_name,
                seed=seed,
                motion=motion,  # type: ignore[arg-type]
                sensor_body=sensor_body,
                object_body=object_body,
                start_time=start_time,
                jitter_ms=jitter_ms,
                dropout_prob=dropout_prob,
                loss_prob=loss_prob,
            )
        except ValidationError as e:
            raise typer.BadParameter(str(e)) from e
        stop = threading.Event()
        mode = "multicast" if multicast else "unicast"
        typer.echo(
            f"simulated Motive on {host}:{command_port}/{data_port} ({mode}, {rate:g} Hz); Ctrl-C stops"
        )
        with _stop_on_signals(stop):
            run_sim_motive(config, stop_event=stop)

    @bench.command("capture")
    def bench_capture(
        minutes: float = typer.Option(0.5, min=0.05, help="Length of the simulated recording (minutes)."),
        rate: float = typer.Option(10.0, help="Recording rate (Hz)."),
        mocap_rate: float = typer.Option(120.0, help="Simulated Motive camera rate (Hz)."),
        seed: int = typer.Option(0, help="Scenario seed."),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the figures as JSON here."),
    ) -> None:
        """Decode speed, a simulated 10 Hz recording over UDP (jitter, loss, alignment error, CPU), NatNet parse rate."""
        from unit_collect.capture_bench import run_capture_bench

        report = run_capture_bench(minutes=minutes, rate_hz=rate, mocap_rate_hz=mocap_rate, seed=seed)
        for line in report.lines():
            typer.echo(line)
        if json_out is not None:
            json_out.write_text(report.model_dump_json(indent=1))
