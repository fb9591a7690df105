"""`unit-collect` commands: capture (`record`, `devices`, `sim-motive`, `bench capture`).

``record`` drives :class:`unit_collect.app.recorder.Recorder` headless: it opens the sensor and the mocap
source named on the command line, records one episode into a dataset (created if missing, appended to
otherwise), prints a health line every ``--health-every`` seconds and ends the episode cleanly on
Ctrl-C (SIGINT) or SIGTERM. With ``--sensor sim --mocap sim`` the simulated Mini and the simulated
Motive share one :class:`hardware.sim.Scenario`, so the recorded poses can be checked against the truth
(``data/true_6Dpose``). See docs/recording.md.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import typer

from unit_collect.app.cli.options import capture_modes, dataset_dir_problem, parse_size


def _body(name: str) -> str | None:
    """``--sensor-body none`` selects single-rigid-body mode (the object's world pose)."""
    return None if name.strip().lower() in ("", "none") else name


class _Interrupt:
    """Set by SIGINT/SIGTERM: ``event`` for threads to wait on, ``name`` of the signal for messages."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.name = ""

    @contextlib.contextmanager
    def installed(self) -> Iterator[_Interrupt]:
        """Catch SIGINT and SIGTERM for the duration of the block (the old handlers come back after)."""

        def handler(signum: int, _frame: Any) -> None:
            self.name = signal.Signals(signum).name
            self.event.set()

        old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)


#: RecorderConfig fields -> `record` options, for error messages.
_RECORD_OPTIONS = {
    "rate_hz": "--rate",
    "countdown_s": "--countdown",
    "max_gap_s": "--max-gap",
    "latency_offset_s": "--latency-offset",
    "target_minutes": "--target-minutes",
}
#: Fields of the models open_rig fills (simulated Motive, scenario, simulated Mini) -> `record` options.
_RIG_OPTIONS = {
    "SimMotiveConfig.rate_hz": "--mocap-rate",
    "SimMotiveConfig.object": "--object",
    "object_name": "--object",
    "motion": "--motion",
    "seed": "--seed",
    "render_size": "--sim-render-size",
    "sim_render_size": "--sim-render-size",
    "capture": "--capture",
    "mocap_rate_hz": "--mocap-rate",
}


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this module's commands to the root app and the bench group."""

    @app.command("record")
    def record(
        dataset: Path = typer.Argument(
            ..., help="Dataset directory; created if missing, appended to if not."
        ),
        object_name: str = typer.Option(..., "--object", help="Name of the object pressed on the sensor."),
        duration: float = typer.Option(..., "--duration", help="Episode length in seconds (at most a day)."),
        sensor: str = typer.Option("sim", help="sim | sim:OBJECT | gelsight[:SERIAL] | video:PATH"),
        mocap: str = typer.Option("sim", help="sim | none | natnet://HOST[:PORT][?multicast=1]"),
        sensor_body: str = typer.Option("sensor", help="Rigid body of the sensor ('none': world poses)."),
        object_body: str = typer.Option("usb_plug", help="Rigid body of the object."),
        rate: float = typer.Option(10.0, min=0.1, help="Recording rate (Hz), at most the sensor's."),
        countdown: float = typer.Option(0.0, min=0.0, help="Seconds of countdown before recording."),
        seed: int = typer.Option(0, min=0, help="Seed of the simulated scenario (sim only)."),
        motion: str | None = typer.Option(
            None,
            help="press|roll|slide|twist|random|pose (default: pose for usb_plug, random for the others).",
        ),
        mocap_rate: float = typer.Option(120.0, help="Camera rate of the simulated Motive (Hz)."),
        sim_render_size: str | None = typer.Option(
            None, help="Simulated Mini: taxim resolution HxW, e.g. 120x160 (cheaper; output stays 240x320)."
        ),
        capture: str = typer.Option(
            "process",
            help="process: the sensor captures in a process of its own; thread: in this one (old path).",
        ),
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
        from hardware.priority import device_nice, raise_priority
        from unit_collect.app.cli.errors import fail, validation_message
        from unit_collect.app.recorder import (
            Recorder,
            RecorderConfig,
            RigSpec,
            check_duration,
            check_rate,
            check_store_layout,
            episode_meta,
            open_rig,
            rig_layout,
        )
        from unit_collect.core.names import InvalidName, check_label
        from unit_collect.core.store import EpisodeStore, NotAStoreError, StoreError

        try:
            render_size = parse_size(sim_render_size)
        except typer.BadParameter as e:
            raise fail(f"--sim-render-size: {e.message}") from None
        try:  # the names rule of the dashboard: one validation everywhere
            object_name = check_label(object_name, "--object")
            operator = check_label(operator, "--operator") if operator is not None else None
        except InvalidName as e:
            raise fail(str(e)) from None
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
            check_duration(duration, config.rate_hz, name="--duration")
        except ValidationError as e:
            raise fail(validation_message(e, _RECORD_OPTIONS)) from None
        except ValueError as e:
            raise fail(str(e)) from None
        try:
            spec = RigSpec(
                sensor=sensor,
                mocap=mocap,
                object_name=object_name,
                sensor_body=config.sensor_body,
                object_body=object_body,
                seed=seed,
                motion=motion,
                mocap_rate_hz=mocap_rate,
                sim_render_size=render_size,
                capture=capture,
            )
            raise_priority(device_nice())  # before the rig's threads start (hardware.priority)
            rig = open_rig(spec)
            check_rate(config, rig.sensor.info)
            # An existing dataset must take this rig's keys, raw fields and pose frame: say so now, not
            # after the episode.
            layout = rig_layout(rig.sensor.info, config, with_mocap=rig.mocap is not None)
            problem = dataset_dir_problem(dataset)
            if problem:
                raise NotADirectoryError(problem)
            with contextlib.suppress(NotAStoreError), EpisodeStore.open(dataset, mode="r") as existing:
                check_store_layout(existing, layout)
        except ValidationError as e:
            raise fail(validation_message(e, _RIG_OPTIONS)) from None
        except (ValueError, KeyError, HardwareError, StoreError, OSError) as e:
            raise fail(str(e)) from None
        interrupt = _Interrupt()
        with interrupt.installed(), contextlib.ExitStack() as devices:
            # Devices first, the dataset after: a sensor or server that is not there leaves nothing behind.
            try:
                rig.connect()
            except (ValueError, HardwareError) as e:
                raise fail(str(e)) from None
            devices.callback(rig.disconnect)
            if interrupt.event.is_set():  # Ctrl-C while the devices were starting
                typer.echo("interrupted before recording: no episode")
                raise typer.Exit(1)
            try:  # a new dataset says which frame its poses are in (single-body mode: the world's)
                conventions = {"pose_frame": layout.pose_frame} if layout.pose_frame else None
                store = EpisodeStore.create(dataset, exist_ok=True, conventions=conventions)
            except (StoreError, OSError) as e:
                raise fail(str(e)) from None
            with store:
                try:
                    recorder = Recorder(store, rig.sensor, rig.mocap, config).connect()
                except (ValueError, HardwareError) as e:
                    raise fail(str(e)) from None
                with recorder:
                    meta = episode_meta(
                        rig, config, object_name=object_name, operator=operator, session=session, notes=notes
                    )
                    recorder.start_episode(meta, duration_s=duration)
                    typer.echo(
                        f"recording {object_name!r} for {duration:g} s into {store.path} (Ctrl-C ends it)"
                    )
                    next_line = time.monotonic() + health_every
                    while not recorder.wait(0.05):
                        if interrupt.event.is_set():
                            recorder.stop(reason=f"interrupted ({interrupt.name})")
                            break
                        if time.monotonic() >= next_line:
                            typer.echo(recorder.status().line())
                            next_line += health_every
                    result = recorder.last_result
        if result is None or result.index is None:
            typer.echo(result.line() if result is not None else "no episode was committed")
            raise typer.Exit(1)
        typer.echo(result.line())

    @app.command("devices")
    def devices(
        natnet: str | None = typer.Option(None, "--natnet", help="Test a NatNet server at HOST[:PORT]."),
        timeout: float = typer.Option(2.0, min=0.1, help="Seconds to wait for the NatNet server."),
        listen: float = typer.Option(1.0, min=0.1, max=60.0, help="Seconds to stream from it."),
    ) -> None:
        """List the tactile sensors found here and (with --natnet) test a Motive server."""
        from hardware.errors import HardwareError, MocapSpecError
        from hardware.natnet.backend import open_natnet
        from hardware.natnet.client import probe_natnet
        from hardware.sensor import find_sensors
        from unit_collect.app.cli.errors import fail

        if natnet is not None:  # a bad address is a usage error: say so before anything else
            try:  # the parser `record --mocap natnet://...` uses: every option of the spec applies
                source = open_natnet(natnet, connect_timeout_s=timeout)
            except MocapSpecError as e:
                raise fail(f"--natnet: {e}") from None
            host, port = source.host, source.command_port
        for info in find_sensors():
            where = f" at {info.device}" if info.device else ""
            typer.echo(f"sensor  {info.spec:24s} {info.name}{where}")
        if natnet is None:
            return
        address = f"{host}:{port}"
        try:
            info = probe_natnet(host, port, timeout_s=timeout)
        except HardwareError as e:
            typer.echo(f"natnet  {address}: {e}", err=True)
            raise typer.Exit(1) from None
        version = ".".join(map(str, info.natnet_version[:2]))
        app_version = ".".join(map(str, info.app_version))
        mode = f"multicast {info.multicast_group}" if info.multicast else "unicast"
        typer.echo(
            f"natnet  {address}: {info.app_name} {app_version}, NatNet {version}, {mode}, data port "
            f"{info.data_port}, clock {info.clock_frequency_hz} Hz"
        )
        # Stream for --listen seconds: rigid body names, rate, latency, tracking. The server says whether it
        # multicasts; the spec's local= (the interface that joins the group) and up= apply.
        source.multicast = info.multicast
        try:
            with source:
                time.sleep(listen)
                st = source.stats()
        except HardwareError as e:
            typer.echo(f"natnet  {address}: streaming failed: {e}", err=True)
            raise typer.Exit(1) from e
        tracking = (
            ", ".join(f"{k} {'tracked' if v else 'NOT tracked'}" for k, v in st.tracking.items()) or "none"
        )
        latency = f"{st.system_latency_ms:.1f} ms" if st.system_latency_ms is not None else "n/a"
        typer.echo(
            f"natnet  {address}: {st.frames} frames in {listen:g} s ({st.rate_hz:.0f} Hz), drops {st.drops}, "
            f"malformed {st.malformed}, foreign {st.foreign}, system latency {latency}; "
            f"rigid bodies: {tracking}"
        )
        if st.frames == 0:
            typer.echo(f"natnet  {address}: the server answered but streamed no frames", err=True)
            raise typer.Exit(1)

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

        from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig
        from hardware.sim.objects import UnknownObject
        from unit_collect.app.cli.errors import fail, validation_message

        interrupt = _Interrupt()
        # Caught before the ports are announced: a SIGTERM right after that line is a clean stop.
        with interrupt.installed():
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
                motive = SimMotive(config).start()
            except ValidationError as e:
                raise fail(validation_message(e, {"rate_hz": "--rate", "object": "--object"})) from None
            except UnknownObject as e:
                raise fail(f"--object: {e}") from None
            except OSError as e:  # a port in use, a host that is not this machine's
                raise fail(str(e)) from None
            mode = "multicast" if multicast else "unicast"
            typer.echo(  # the bound ports: with 0 the system chose them
                f"simulated Motive on {host}:{motive.command_port}/{motive.data_port} ({mode}, {rate:g} Hz); "
                "Ctrl-C stops"
            )
            motive.serve(interrupt.event)

    @bench.command("capture")
    def bench_capture(
        minutes: float = typer.Option(0.5, min=0.02, help="Length of the simulated recording (minutes)."),
        rate: float = typer.Option(10.0, help="Recording rate (Hz)."),
        mocap_rate: float = typer.Option(120.0, help="Simulated Motive camera rate (Hz)."),
        seed: int = typer.Option(0, help="Scenario seed."),
        motion: str = typer.Option("random", help="Scenario motion (random: press/slide/twist/roll)."),
        sim_render_size: str | None = typer.Option(None, help="Simulated Mini taxim resolution HxW."),
        decode: bool = typer.Option(True, help="Run the decode benchmark."),
        record: bool = typer.Option(True, help="Run the simulated recording."),
        parse: bool = typer.Option(True, help="Run the NatNet parse benchmark."),
        capture: str = typer.Option(
            "process", help="process, thread (the in-process capture of before), or both: one recording each."
        ),
        hogs: int = typer.Option(0, min=0, help="Busy-loop processes running during the recordings."),
        train: bool = typer.Option(False, help="Run a tiny pretraining job during the recordings."),
        warmup: float = typer.Option(10.0, min=0.0, help="Seconds the rig runs live before each recording."),
        json_out: Path | None = typer.Option(
            None, "--json-out", "--json", help="Also write the figures as JSON here (--json: old spelling)."
        ),
    ) -> None:
        """Decode speed, a simulated recording over UDP (jitter, loss, alignment, CPU), NatNet parsing."""
        import json

        from pydantic import ValidationError

        from hardware.natnet.sim_motive import SimMotiveConfig
        from hardware.sim.scenario import ScenarioConfig
        from unit_collect.app.cli.errors import fail, validation_message
        from unit_collect.app.recorder import RecorderConfig

        if not (decode or record or parse):
            raise fail("nothing to run: --no-decode, --no-record and --no-parse leave no benchmark")
        try:
            modes = capture_modes(capture)
        except typer.BadParameter as e:
            raise fail(f"--capture: {e.message}") from None
        # Every option is checked before the benchmarks run (minutes), not when its part starts.
        try:
            render_size = parse_size(sim_render_size)
        except typer.BadParameter as e:
            raise fail(f"--sim-render-size: {e.message}") from None
        try:
            RecorderConfig(rate_hz=rate)
            SimMotiveConfig(rate_hz=mocap_rate, seed=seed, motion=motion)  # type: ignore[arg-type]
            ScenarioConfig(object_name="usb_plug", seed=seed, motion=motion)  # type: ignore[arg-type]
        except ValidationError as e:
            raise fail(
                validation_message(
                    e, {"RecorderConfig.rate_hz": "--rate", "SimMotiveConfig.rate_hz": "--mocap-rate"}
                )
            ) from None
        if json_out is not None:  # where the figures go must exist before the run, not after it
            try:
                json_out.parent.mkdir(parents=True, exist_ok=True)
                if json_out.is_dir():
                    raise IsADirectoryError(
                        f"{json_out} is a folder; give a file name, e.g. {json_out}/x.json"
                    )
                if not os.access(json_out.parent, os.W_OK):
                    raise PermissionError(f"the folder {json_out.parent} is not writable")
            except OSError as e:
                raise fail(f"--json-out: cannot write {json_out}: {e}") from None
        figures: dict[str, Any] = {}
        if decode:
            from hardware.bench import bench_decode

            d = figures["decode"] = bench_decode()
            typer.echo(
                f"decode+crop+resize 3280x2464 MJPG ({d['frame_bytes'] / 1e6:.2f} MB, 1 core): full "
                f"{d['full_ms']:.1f} ms, reduced (1/{d['reduction']}) {d['reduced_ms']:.1f} ms, "
                f"{d['speedup']:.1f}x"
            )
        if record:
            from unit_collect.app.recorder.bench import BackgroundLoad, bench_recording, recording_lines

            with BackgroundLoad(hogs=hogs, train=train) as load:
                typer.echo(f"background load: {load.describe()}")
                for mode in modes:
                    try:
                        r = bench_recording(
                            minutes=minutes,
                            rate_hz=rate,
                            mocap_rate_hz=mocap_rate,
                            seed=seed,
                            motion=motion,
                            render_size=render_size,
                            capture=mode,  # type: ignore[arg-type]  (checked above)
                            warmup_s=warmup,
                        )
                    except RuntimeError as e:
                        typer.echo(f"recording benchmark failed: {e}", err=True)
                        raise typer.Exit(1) from e
                    r["load"] = {"hogs": hogs, "train": train, "job": load.job_state}
                    figures.setdefault("recordings", []).append(r)
                    figures["recording"] = figures["recordings"][0]  # the first one, as before
                    for line in recording_lines(r):
                        typer.echo(line)
        if parse:
            from hardware.natnet.bench import bench_parse

            p = figures["natnet_parse"] = bench_parse()
            theirs = p.get("natnet_pkg_frames_per_s")
            typer.echo(
                f"NatNet {p['natnet_version']} frames parsed ({p['packet_bytes']} B): ours "
                f"{p['ours_frames_per_s']:,.0f}/s, client path {p['client_frames_per_s']:,.0f}/s, natnet pkg "
                + (f"{theirs:,.0f}/s" if theirs else f"n/a ({p.get('natnet_pkg_error')})")
            )
        if json_out is not None:
            json_out.write_text(json.dumps(figures, indent=1))
