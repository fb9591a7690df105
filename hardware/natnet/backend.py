"""The registry's factories for the mocap schemes ``natnet`` and ``sim`` (see :mod:`hardware.registry`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from hardware.natnet.client import NatNetClient
from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig
from hardware.natnet.spec import client_options

if TYPE_CHECKING:
    from hardware.sim.scenario import Scenario


def open_natnet(spec: str, **kwargs: Any) -> NatNetClient:
    """A (not yet connected) client for ``natnet://HOST[:PORT][?multicast=1&up=y|z&local=IP]`` (or the
    same without ``natnet://``) with every option of the spec applied. ``kwargs`` go to
    :class:`NatNetClient` (``bodies=``, ``connect_timeout_s=``, ...)."""
    return NatNetClient(**client_options(spec), **kwargs)  # type: ignore[arg-type]  (checked there)


def open_sim(
    spec: str = "sim",
    *,
    sim: SimMotiveConfig | None = None,
    scenario: Scenario | None = None,
    process: bool = False,
    **kwargs: Any,
) -> NatNetClient:
    """A simulated Motive on loopback (ephemeral ports) configured by ``sim``, started and stopped with the
    returned client, which talks to it over real UDP. Pass the ``scenario`` that the simulated sensor
    follows so both share one truth (else one is built from ``sim``); with ``process`` the server runs
    in a process of its own (:class:`~hardware.natnet.sim_process.SimMotiveProcess`), which builds the
    scenario from ``sim`` (give it the sensor's object, seed, motion and start time). ``kwargs`` go to
    the client."""
    config = (sim or SimMotiveConfig()).model_copy(update={"command_port": 0, "data_port": 0})
    if process:
        from hardware.natnet.sim_process import SimMotiveProcess

        return NatNetClient.for_server(SimMotiveProcess(config), **kwargs)  # type: ignore[arg-type]
    return NatNetClient.for_server(SimMotive(config, scenario=scenario), **kwargs)


__all__ = ["open_natnet", "open_sim"]
