"""Simulated GelSight Mini: a deterministic scenario, an object library and a taxim renderer.

``Scenario`` and the object library are light (numpy only); ``SimSensor`` and the renderer import jax
lazily when they first render, so the simulated Motive can use the scenario without jax.
"""

from __future__ import annotations

from hardware.sim.objects import OBJECT_NAMES, TactileObject, UnknownObject, get_object, object_label
from hardware.sim.scenario import Contact, Scenario, ScenarioConfig

__all__ = [
    "OBJECT_NAMES",
    "Contact",
    "Scenario",
    "ScenarioConfig",
    "TactileObject",
    "UnknownObject",
    "get_object",
    "object_label",
]
