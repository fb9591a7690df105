"""Opening the sensor and the mocap source named by ``--sensor`` / ``--mocap`` for the service.

With ``--sensor sim[:OBJECT] --mocap sim`` both simulators follow one scenario (same object, seed, motion
and start time), so the simulated Motive streams exactly the poses the simulated Mini is pressed with;
their rigid body names are the recorder's. A device that cannot be opened does not stop the service:
the error is kept and shown by ``/api/health`` and the Collect page.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from unit_collect.app.recorder import RecorderConfig

logger = logging.getLogger(__name__)

SIM_MOTION = "random"


def default_object(sensor_spec: str) -> str:
    """The object a spec presses (``sim:nut`` -> ``nut``; ``sim`` -> the simulator's default)."""
    kind, _, arg = sensor_spec.partition(":")
    if kind.strip().lower() == "sim":
        return arg or "ball"
    return "object"


def is_sim(sensor_spec: str) -> bool:
    return sensor_spec.split(":", 1)[0].strip().lower() == "sim"


def is_sim_pair(sensor_spec: str, mocap_spec: str) -> bool:
    """Both simulated: they share a scenario, and the object's rigid body is named after the object."""
    return is_sim(sensor_spec) and mocap_spec.strip().lower() == "sim"


def open_devices(
    sensor_spec: str,
    mocap_spec: str,
    config: RecorderConfig,
    *,
    sim_render_size: tuple[int, int] | None = None,
) -> tuple[Any | None, Any | None, str | None, str | None]:
    """Connected ``(sensor, mocap, sensor_error, mocap_error)``; a device that failed is None + its error.

    ``sim_render_size`` (H, W) renders the simulated Mini smaller (then resized to 240x320): faster on a
    loaded machine.
    """
    from hardware.mocap import open_mocap
    from hardware.sensor import open_sensor

    sensor_options: dict[str, Any] = {}
    mocap_options: dict[str, Any] = {}
    if is_sim(sensor_spec) and sim_render_size is not None:
        sensor_options["render_size"] = tuple(sim_render_size)
    if is_sim_pair(sensor_spec, mocap_spec):
        from hardware.natnet.sim_motive import SimMotiveConfig
        from hardware.sim import Scenario

        obj = default_object(sensor_spec)
        start = time.time()
        sensor_options["scenario"] = Scenario(obj, 0, SIM_MOTION, start)
        mocap_options["sim"] = SimMotiveConfig(
            object=obj,
            motion=SIM_MOTION,
            start_time=start,
            sensor_body=config.sensor_body or "sensor",
            object_body=config.object_body,
        )
    sensor = mocap = None
    sensor_error = mocap_error = None
    try:
        sensor = open_sensor(sensor_spec, **sensor_options)
        sensor.connect()
    except Exception as exc:  # any device failure is reported, not fatal
        logger.error("sensor %s: %s", sensor_spec, exc)
        sensor, sensor_error = None, f"{type(exc).__name__}: {exc}"
    try:
        bodies = [b for b in (config.sensor_body, config.object_body) if b]
        mocap = open_mocap(mocap_spec, bodies=bodies, **mocap_options)
        if mocap is not None:
            mocap.connect()
    except Exception as exc:
        logger.error("mocap %s: %s", mocap_spec, exc)
        mocap, mocap_error = None, f"{type(exc).__name__}: {exc}"
    return sensor, mocap, sensor_error, mocap_error
