"""Device backends by spec scheme: ``"sim:usb_plug"`` -> the simulated Mini, ``"natnet://HOST"`` -> NatNet.

A spec is ``SCHEME`` or ``SCHEME:REST`` (``natnet://HOST`` has the scheme ``natnet``); the scheme is
case-insensitive. Each scheme maps to a factory named ``"module:attribute"`` that is imported the first
time the scheme is opened, so an optional dependency (jax for the simulator) loads only for the rig that
uses it, and the device contracts (:mod:`hardware.sensor`, :mod:`hardware.mocap`) never import a backend:
backends import the contract, the contract reaches backends only through this table.

A factory is called as ``factory(spec, **options)`` with the whole spec as typed and returns an
unconnected device; it raises :class:`~hardware.errors.SpecError` for a malformed rest of the spec.

Adding a backend: write its package (a ``TactileSensor`` or ``MocapSource`` subclass and a factory),
then register it, here for a built-in one or from your own code::

    SENSORS.register("digit", "my_rig.digit:open_spec", forms=("digit", "digit:SERIAL"))

``find`` (sensors only) names a function ``find(roots: DeviceRoots) -> list[SensorInfo]`` that lists the
devices of that kind attached here (``unit-collect devices``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hardware.errors import MocapSpecError, SensorSpecError, SpecError

Factory = Callable[..., Any]


@dataclass(frozen=True)
class Backend:
    """One registered scheme: its factory (``"module:attr"`` or a callable), the spec forms it takes (for
    messages and help texts) and, for sensors, a finder of attached devices."""

    scheme: str
    factory: str | Factory
    forms: tuple[str, ...]
    find: str | Callable[..., list[Any]] | None = None


def resolve(target: str | Callable[..., Any]) -> Callable[..., Any]:
    """The callable named by ``"package.module:attr[.attr]"`` (imported now), or ``target`` itself."""
    if callable(target):
        return target
    module_name, _, attr = target.partition(":")
    obj: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def spec_scheme(spec: str) -> str:
    """The scheme of a spec: the text before the first ``:``, stripped and lower case."""
    return spec.strip().partition(":")[0].strip().lower()


class Registry:
    """Scheme -> :class:`Backend` for one kind of device (``"sensor"``, ``"mocap"``)."""

    def __init__(self, kind: str, error: type[SpecError]) -> None:
        self.kind = kind
        self._error = error
        self._backends: dict[str, Backend] = {}

    def register(
        self,
        scheme: str,
        factory: str | Factory,
        *,
        forms: tuple[str, ...],
        find: str | Callable[..., list[Any]] | None = None,
    ) -> None:
        """Make ``scheme`` open through ``factory``; registering a scheme again replaces it."""
        key = scheme.strip().lower()
        if not key or ":" in key:
            raise ValueError(f"a {self.kind} scheme is a non-empty word without ':', got {scheme!r}")
        self._backends[key] = Backend(key, factory, tuple(forms), find)

    def backends(self) -> list[Backend]:
        """The registered backends, in registration order."""
        return list(self._backends.values())

    @property
    def forms(self) -> str:
        """Every accepted spec form, e.g. ``"sim, sim:OBJECT, gelsight, ..."`` (for messages)."""
        return ", ".join(form for b in self._backends.values() for form in b.forms)

    def backend(self, spec: str) -> Backend:
        """The backend of ``spec``'s scheme; the kind's ``SpecError`` listing the forms if none."""
        backend = self._backends.get(spec_scheme(spec))
        if backend is None:
            raise self._error(f"unknown {self.kind} spec {spec!r}; use one of: {self.forms}")
        return backend

    def open(self, spec: str, **options: Any) -> Any:
        """``factory(spec, **options)`` of ``spec``'s backend: an unconnected device."""
        return resolve(self.backend(spec).factory)(spec.strip(), **options)

    def open_as(self, scheme: str, spec: str, **options: Any) -> Any:
        """Like :meth:`open` with ``scheme``'s backend, whatever ``spec`` starts with (``natnet_client``
        takes ``HOST[:PORT]`` without ``natnet://``)."""
        return resolve(self.backend(scheme).factory)(spec.strip(), **options)


#: Tactile sensors: ``hardware.sensor.open_sensor(spec)`` opens through this table.
SENSORS = Registry("sensor", SensorSpecError)
SENSORS.register(
    "sim", "hardware.sim.sensor:open_spec", forms=("sim", "sim:OBJECT"), find="hardware.sim.sensor:find"
)
SENSORS.register(
    "gelsight",
    "hardware.gelsight:open_spec",
    forms=("gelsight", "gelsight:SERIAL"),
    find="hardware.gelsight:find",
)
SENSORS.register("video", "hardware.video:open_spec", forms=("video:PATH",))

#: Mocap sources: ``hardware.mocap.open_mocap(spec)`` opens through this table (``none`` is no source).
MOCAP = Registry("mocap", MocapSpecError)
MOCAP.register("none", lambda spec, **options: None, forms=("none",))
MOCAP.register("sim", "hardware.natnet.backend:open_sim", forms=("sim",))
MOCAP.register("natnet", "hardware.natnet.backend:open_natnet", forms=("natnet://HOST[:PORT]",))

__all__ = ["MOCAP", "SENSORS", "Backend", "Registry", "resolve", "spec_scheme"]
