"""`unit-collect sim-dataset`: write a simulated dataset offline; `unit-collect bench sim-render`."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this module's commands to the root app and the bench group."""

    @app.command("sim-dataset")
    def sim_dataset(
        dataset: str = typer.Argument(..., help="Dataset folder (replay_buffer.zarr is made inside)."),
        objects: str = typer.Option("ball", help="Comma-separated library objects, e.g. ball,usb_plug."),
        episodes: int = typer.Option(
            4, min=1, help="Episodes PER OBJECT (an object named twice gets twice)."
        ),
        frames: int = typer.Option(12, min=1, help="Frames per episode."),
        seed: int = typer.Option(
            0, min=0, help="Seed of all scenarios (each episode's: seed, store index, object)."
        ),
        rate: float = typer.Option(10.0, min=0.1, max=60.0, help="Frame rate (Hz) of the timestamps."),
        motion: str = typer.Option(
            None,
            help="press, roll, slide, twist, random, pose, explore (pretraining: presses at varied spots, "
            "depths, tilts; few blank frames) or hold (pose: the object stays on the gel while its pose "
            "wanders; every frame another pose). Default: pose for usb_plug, else random. In the cycle "
            "motions (all but hold) the object lifts off between contacts: those frames are blank and "
            "their poses are INTERPOLATED along the travel path; the per-frame `contact` key (bool) and "
            "`contact_area_mm2` mark them, and pose jobs train on contact frames only.",
        ),
        scenario: list[str] = typer.Option(
            [],
            "--scenario",
            help="FIELD=VALUE of hardware.sim.scenario.ScenarioConfig for every episode, repeatable, e.g. "
            "--scenario pose_yaw_deg=90 --scenario offset_mm=2 (docs/science.md lists the settings the "
            "science benchmark uses).",
        ),
        render_size: str = typer.Option(
            "240x320",
            help="taxim's resolution HxW; 120x160 is ~4x cheaper and the same imprint for model inputs up "
            "to 64x80. Frames are stored at 240x320 either way.",
        ),
        pose_noise_mm: float = typer.Option(0.0, min=0.0, help="Simulated mocap noise on 6Dpose (mm)."),
        pose_noise_deg: float = typer.Option(0.0, min=0.0, help="Simulated mocap noise on 6Dpose (deg)."),
        markers: bool = typer.Option(True, help="Draw the 7x9 markers and store shear."),
        append: bool = typer.Option(False, help="Add episodes to an existing dataset."),
        image_codec: str = typer.Option("lossless", help="lossless, zstd, lz4 or jpeg."),
    ) -> None:
        """Render a simulated GelSight Mini dataset offline (taxim, not real time) into DATASET.

        Keys per frame: tactile_image, 6Dpose/3Dpose (the measured pose), true_6Dpose, timestamp,
        pose_valid, label, shear, contact (bool, simulator truth) and contact_area_mm2. Frames with
        contact False (lift-off, travel) carry interpolated poses: pose jobs drop them by default.
        """
        from pydantic import ValidationError

        from hardware.sim.objects import OBJECT_NAMES, UnknownObject
        from unit_collect.app.cli.errors import fail, validation_message
        from unit_collect.app.cli.options import dataset_dir_problem
        from unit_collect.app.sim_dataset import write_sim_dataset
        from unit_collect.core.store import StoreError, StoreExistsError

        names = [o.strip() for o in objects.split(",") if o.strip()]
        size = _parse_size(render_size, "--render-size")
        fields = _parse_fields(scenario)
        if not names:
            raise fail(f"--objects: name at least one object (allowed: {', '.join(OBJECT_NAMES)})")
        problem = dataset_dir_problem(Path(dataset))
        if problem:
            raise fail(problem)
        try:
            summary = write_sim_dataset(
                dataset,
                objects=names,
                episodes=episodes,
                frames=frames,
                seed=seed,
                rate_hz=rate,
                motion=motion,
                pose_noise_mm=pose_noise_mm,
                pose_noise_deg=pose_noise_deg,
                markers=markers,
                append=append,
                image_codec=image_codec,
                scenario=fields,
                render_size=size,
            )
        except ValidationError as exc:
            raise fail(
                validation_message(exc, {"rate_hz": "--rate", "render_size": "--render-size"})
            ) from None
        except StoreExistsError as exc:
            if append:  # it exists and still could not be appended to: the store says why
                raise fail(str(exc)) from None
            raise fail(
                f"{dataset} already holds a dataset: pass --append to add episodes to it, or choose "
                "another folder"
            ) from None
        except (UnknownObject, StoreError, OSError) as exc:
            raise fail(str(exc)) from None
        typer.echo(
            f"wrote {summary.episodes} episode{'s' * (summary.episodes != 1)}, {summary.frames} "
            f"frame{'s' * (summary.frames != 1)} of {', '.join(dict.fromkeys(summary.objects))} "
            f"to {summary.path} in {summary.seconds:.1f} s "
            f"({summary.taxim_frames} rendered, {summary.cache_hits} from the frame cache)"
        )

    @bench.command("sim-render")
    def bench_sim(
        frames: int = typer.Option(24, min=1, help="Contact frames to render."),
        size: str = typer.Option("240x320", help="taxim resolution HxW, e.g. 240x320 or 480x640."),
        batch: int = typer.Option(4, min=1, help="Frames per taxim call."),
        shadow: bool = typer.Option(False, help="taxim shadows."),
        live: float = typer.Option(0.0, min=0.0, help="Also run the live 10 Hz sensor this many seconds."),
    ) -> None:
        """Frames per second of the simulated GelSight Mini (no frame cache); --live: the live sensor."""
        from hardware.bench import bench_sim_render, bench_sim_sensor

        h, w = _parse_size(size, "--size")
        result = bench_sim_render(frames, render_size=(h, w), batch_size=batch, with_shadow=shadow)
        typer.echo(json.dumps(result))
        if live > 0:
            typer.echo(json.dumps(bench_sim_sensor(live, render_size=(h, w))))


def _parse_size(text: str, flag: str) -> tuple[int, int]:
    """``"120x160"`` -> ``(120, 160)``; a clear usage error otherwise."""
    from unit_collect.app.cli.errors import fail

    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise fail(f"{flag} {text!r}: use HxW, e.g. 240x320") from None
    if h < 16 or w < 16:
        raise fail(f"{flag} {text!r}: height and width must be at least 16 pixels")
    return h, w


def _parse_fields(items: list[str]) -> dict[str, object]:
    """``["pose_yaw_deg=90"]`` -> ``{"pose_yaw_deg": 90}`` (values as YAML scalars), checked against
    :class:`hardware.sim.scenario.ScenarioConfig` so a typo names the allowed fields."""
    import yaml
    from pydantic import ValidationError

    from hardware.sim.scenario import ScenarioConfig
    from unit_collect.app.cli.errors import fail, validation_message

    reserved = {"object_name", "seed", "motion", "start_time"}  # set per episode / by --motion
    allowed = sorted(set(ScenarioConfig.model_fields) - reserved)
    out: dict[str, object] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or key not in allowed:
            raise fail(f"--scenario {item!r}: use FIELD=VALUE with FIELD one of {', '.join(allowed)}")
        try:
            out[key] = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise fail(f"--scenario {item!r}: cannot parse the value") from None
    try:
        ScenarioConfig(**out)
    except ValidationError as exc:
        fields = {name: f"--scenario {name}" for name in out}
        raise fail(validation_message(exc, fields)) from None
    return out
