"""The service's rig spec: ``--sensor`` / ``--mocap`` (and ``--sim-render-size``) as a
:class:`~unit_collect.app.recorder.RigSpec`, opened by the same :func:`~unit_collect.app.recorder.open_rig`
as ``unit-collect record`` with the same defaults. A device that cannot be opened does not stop the
service: its error is kept and shown by ``/api/health`` and the Collect page.
"""

from __future__ import annotations

from unit_collect.app.recorder import RigSpec
from unit_collect.app.service.settings import ServiceSettings


def default_object(sensor_spec: str) -> str:
    """The object a spec presses (``sim:nut`` -> ``nut``; ``sim`` -> the simulator's default)."""
    spec = RigSpec(sensor=sensor_spec, mocap="none")
    return spec.sim_object() if spec.is_sim_sensor else "object"


def rig_spec(settings: ServiceSettings) -> RigSpec:
    """The rig the service records with."""
    return RigSpec(
        sensor=settings.sensor,
        mocap=settings.mocap,
        object_name=default_object(settings.sensor),
        sim_render_size=settings.sim_render_size,
        mocap_rate_hz=settings.sim_mocap_rate_hz,
        capture=settings.capture,
    )
