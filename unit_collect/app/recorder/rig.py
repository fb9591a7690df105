"""One rig spec, one way to open it, one way to describe an episode it records.

``unit-collect record``, ``bench capture`` and the dashboard all go through :func:`open_rig` with a
:class:`RigSpec` (the same defaults everywhere) and describe each episode with :func:`episode_meta`, so
an episode's provenance (sensor serial, crop, camera settings read back, the specs, the recorder config,
the simulated scenario) does not depend on which front end recorded it.

In simulation one :class:`hardware.sim.Scenario` (object, seed, motion, start time) drives both the
simulated Mini and the simulated Motive (over real UDP on loopback), so recorded poses can be checked
against the truth. With ``capture="process"`` (the default) the sensor captures in a process of its
own (:class:`hardware.capture.ProcessSensor`), and a simulated Motive serves from one
(:class:`hardware.natnet.sim_process.SimMotiveProcess`); ``"thread"`` keeps both in this process.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from hardware.mocap import MocapSource, open_mocap
from hardware.registry import spec_scheme
from hardware.sensor import TactileSensor, open_sensor
from hardware.sim.scenario import Motion
from unit_collect.app.recorder.config import RecorderConfig
from unit_collect.core.store import EpisodeMeta

if TYPE_CHECKING:
    from hardware.sim import Scenario

log = logging.getLogger(__name__)

CaptureMode = Literal["process", "thread"]
#: How far ahead of the clock the simulated Mini renders in a capture process (s): load spikes are
#: absorbed by frames rendered before they are due.
SIM_LOOKAHEAD_S = 5.0


class RigSpec(BaseModel):
    """Which devices a recording uses and how they are set up (the same defaults for every front end)."""

    model_config = ConfigDict(extra="forbid")

    sensor: str = Field("sim", min_length=1, description="sim | sim:OBJECT | gelsight[:SERIAL] | video:PATH")
    mocap: str = Field("sim", min_length=1, description="none | sim | natnet://HOST[:PORT][?multicast=1...]")
    object_name: str | None = Field(
        None,
        description="The object pressed; in simulation also the scenario's (default: sim:OBJECT's, or ball).",
    )
    sensor_body: str | None = Field(
        "sensor", description="Mocap rigid body of the sensor; None: single body."
    )
    object_body: str = Field("usb_plug", min_length=1, description="Mocap rigid body of the object.")
    seed: int = Field(0, ge=0, description="Seed of the simulated scenario.")
    motion: Motion | None = Field(
        None,
        description="Simulated motion (default: pose for usb_plug, random for the others).",
    )
    mocap_rate_hz: float = Field(120.0, gt=0, le=360, description="Camera rate of the simulated Motive (Hz).")
    start_time: float | None = Field(None, description="Scenario start (host epoch s); default: when opened.")
    sim_render_size: tuple[int, int] | None = Field(
        None, description="Simulated Mini: taxim resolution (H, W); output stays 240x320."
    )
    capture: CaptureMode = Field(
        "process", description="process: the devices run in processes of their own; thread: in this one."
    )

    @property
    def is_sim_sensor(self) -> bool:
        return spec_scheme(self.sensor) == "sim"

    @property
    def is_sim_mocap(self) -> bool:
        return spec_scheme(self.mocap) == "sim"

    def sim_object(self) -> str:
        """The simulated object: the one in ``sim:OBJECT``, else ``object_name``, else ``ball``."""
        named = self.sensor.partition(":")[2].strip() if self.is_sim_sensor else ""
        return named or self.object_name or "ball"

    @property
    def bodies(self) -> list[str]:
        return [b for b in (self.sensor_body, self.object_body) if b]

    def recorder_config(self, **fields: Any) -> RecorderConfig:
        """A :class:`RecorderConfig` with this rig's rigid body names (and ``fields``)."""
        return RecorderConfig(sensor_body=self.sensor_body, object_body=self.object_body, **fields)


@dataclass
class DeviceRig:
    """The devices of one recording: a sensor, a mocap source (or ``None``) and, in simulation, the
    scenario both follow (``None`` with real hardware). With ``open_rig(..., keep_going=True)`` a device
    that could not be opened or connected is ``None`` and its error is kept (the dashboard shows it)."""

    spec: RigSpec
    sensor: TactileSensor | None
    mocap: MocapSource | None
    scenario: Scenario | None
    sensor_error: str | None = None
    mocap_error: str | None = None

    def connect(self, *, keep_going: bool = False) -> DeviceRig:
        """Connect the mocap source, then the sensor (the mocap is quick to fail: a wrong address, an
        unknown body). Raises the first failure after disconnecting what connected, unless
        ``keep_going``: then a failed device is dropped and its error kept."""
        connected: list[Any] = []
        for name in ("mocap", "sensor"):
            device = getattr(self, name)
            if device is None:
                continue
            try:
                device.connect()
                connected.append(device)
            except Exception as exc:
                if not keep_going:
                    for other in reversed(connected):
                        other.disconnect()
                    raise
                log.error("%s %s: %s", name, getattr(self.spec, name), exc)
                setattr(self, name, None)
                setattr(self, f"{name}_error", f"{type(exc).__name__}: {exc}")
        return self

    def __enter__(self) -> DeviceRig:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def disconnect(self) -> None:
        """Disconnect both devices (safe to call twice)."""
        for device in (self.sensor, self.mocap):
            if device is not None:
                try:
                    device.disconnect()
                except Exception:
                    log.exception("disconnecting %r failed", device)


def open_rig(
    spec: RigSpec | str = "sim",
    mocap_spec: str | None = None,
    *,
    sensor_options: dict[str, Any] | None = None,
    keep_going: bool = False,
    **fields: Any,
) -> DeviceRig:
    """Open (not connect) the devices of ``spec``.

    ``spec`` is a :class:`RigSpec`, or (the older spelling) the sensor spec with ``mocap_spec`` and the
    other :class:`RigSpec` fields as keywords (``render_size`` in ``sensor_options`` stands for
    ``sim_render_size``). ``sensor_options`` go to the sensor's constructor. A bad spec raises
    (``SensorSpecError``, ``MocapSpecError``, ``UnknownObject``, a pydantic ``ValidationError``) before
    anything runs; with ``keep_going`` the failing device is ``None`` with its error instead.
    """
    options = dict(sensor_options or {})
    if not isinstance(spec, RigSpec):
        if "render_size" in options and "sim_render_size" not in fields:
            fields["sim_render_size"] = options.pop("render_size")
        spec = RigSpec(sensor=spec, mocap=mocap_spec if mocap_spec is not None else "sim", **fields)
    elif mocap_spec is not None or fields:
        raise TypeError("open_rig(RigSpec) takes no mocap_spec or RigSpec fields besides the spec")
    rig = DeviceRig(spec, None, None, None)
    scenario = None
    if spec.is_sim_sensor or spec.is_sim_mocap:
        try:
            scenario = _scenario(spec)
        except Exception as exc:
            if not keep_going:
                raise
            rig.sensor_error = rig.mocap_error = f"{type(exc).__name__}: {exc}"
            return rig
    rig.scenario = scenario
    try:
        rig.sensor = _open_sensor(spec, scenario, options)
    except Exception as exc:
        if not keep_going:
            raise
        rig.sensor_error = f"{type(exc).__name__}: {exc}"
    try:
        rig.mocap = _open_mocap(spec, scenario)
    except Exception as exc:
        if not keep_going:
            if rig.sensor is not None:
                rig.sensor.disconnect()
            raise
        rig.mocap_error = f"{type(exc).__name__}: {exc}"
    return rig


def _scenario(spec: RigSpec) -> Scenario:
    from hardware.sim import OBJECT_NAMES, Scenario, UnknownObject
    from hardware.sim.sensor import default_motion

    name = spec.sim_object()
    if name not in OBJECT_NAMES:
        raise UnknownObject(
            f"the simulator has no object {name!r} (known: {', '.join(OBJECT_NAMES)}); "
            "pass --object with one of them or --sensor sim:OBJECT"
        )
    start = time.time() if spec.start_time is None else spec.start_time
    return Scenario(name, spec.seed, spec.motion or default_motion(name), start)


def _open_sensor(spec: RigSpec, scenario: Scenario | None, options: dict[str, Any]) -> TactileSensor:
    if spec.is_sim_sensor:
        if spec.sim_render_size is not None:
            options.setdefault("render_size", tuple(spec.sim_render_size))
        if spec.capture == "process":  # the scenario crosses into the process as its config
            options.setdefault("lookahead_s", SIM_LOOKAHEAD_S)
            options["scenario_config"] = scenario.config  # type: ignore[union-attr]
        else:
            options["scenario"] = scenario
    if spec.capture == "process":
        from hardware.capture import ProcessSensor

        # Capture runs before the rest (hardware.priority): a camera's grab and decode are bounded by its
        # frame rate, the simulator's rendering by its lookahead; the recorder's threads and the NatNet
        # receiver ask for the same priority, so rendering ahead cannot starve them either.
        return ProcessSensor(spec.sensor, **options)
    return open_sensor(spec.sensor, **options)


def _open_mocap(spec: RigSpec, scenario: Scenario | None) -> MocapSource | None:
    if not spec.is_sim_mocap:
        return open_mocap(spec.mocap, bodies=spec.bodies)
    from hardware.natnet.sim_motive import SimMotiveConfig

    sc = scenario.config  # type: ignore[union-attr]  (made whenever the mocap is simulated)
    sim = SimMotiveConfig(
        rate_hz=spec.mocap_rate_hz,
        sensor_body=spec.sensor_body or "sensor",
        object_body=spec.object_body,
        object=sc.object_name,
        seed=sc.seed,
        motion=sc.motion,
        start_time=sc.start_time,
    )
    if spec.capture == "process":  # the simulated Motive in a process of its own, as on a Motive PC
        return open_mocap("sim", bodies=spec.bodies, sim=sim, process=True)
    return open_mocap("sim", bodies=spec.bodies, sim=sim, scenario=scenario)


def episode_meta(
    rig: DeviceRig,
    config: RecorderConfig,
    *,
    object_name: str,
    operator: str | None = None,
    session: str | None = None,
    notes: str = "",
    tags: list[str] | tuple[str, ...] = (),
) -> EpisodeMeta:
    """The metadata of an episode that ``rig`` records with ``config``: what the user said (object,
    operator, session, notes, tags) and the provenance every front end records the same way: the
    sensor's serial, crop and camera settings as read back, ``extra.sensor`` / ``extra.mocap`` (the
    specs), ``extra.capture``, ``extra.recorder`` (the config) and, in simulation, ``extra.scenario``."""
    info = rig.sensor.info if rig.sensor is not None else None
    extra: dict[str, Any] = {
        "sensor": rig.spec.sensor,
        "mocap": rig.spec.mocap,
        "capture": rig.spec.capture,
        "recorder": config.model_dump(mode="json"),
    }
    if rig.scenario is not None:
        extra["scenario"] = rig.scenario.config.model_dump(mode="json")
    return EpisodeMeta(
        object=object_name,
        sensor_serial=info.serial if info else None,
        crop_profile=info.crop if info else None,
        operator=operator,
        session=session,
        notes=notes,
        tags=list(tags),
        camera=dict(info.settings) if info else {},
        extra=extra,
    )
