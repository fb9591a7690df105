"""Simulated GelSight Mini: a deterministic scenario, an object library and a taxim renderer.

Everything here imports without jax: taxim and jax are imported when the first frame is rendered, so
the simulated Motive can use the scenario on a machine without the ``sim`` extra.
"""

from __future__ import annotations

from hardware.sim.objects import OBJECT_NAMES, TactileObject, UnknownObject, get_object, object_label
from hardware.sim.render import SimRenderer
from hardware.sim.scenario import Contact, Scenario, ScenarioConfig
from hardware.sim.sensor import SimSensor, SimSensorConfig

__all__ = [
    "OBJECT_NAMES",
    "Contact",
    "Scenario",
    "ScenarioConfig",
    "SimRenderer",
    "SimSensor",
    "SimSensorConfig",
    "TactileObject",
    "UnknownObject",
    "get_object",
    "object_label",
]
