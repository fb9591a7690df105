"""Shared route dependencies as ``Annotated`` aliases (``def route(jobs: JobsDep): ...``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection

from unit_collect.app.jobs import JobQueue
from unit_collect.app.service.context import ServiceContext
from unit_collect.app.service.datasets import DatasetRegistry
from unit_collect.app.service.errors import Unavailable
from unit_collect.app.service.hub import LiveHub
from unit_collect.app.service.rig import Rig
from unit_collect.app.service.scene import LiveScene
from unit_collect.app.service.settings import ServiceSettings
from unit_collect.app.service.trash import Trash


def get_context(conn: HTTPConnection) -> ServiceContext:
    """The app's :class:`ServiceContext` (HTTP requests and WebSockets alike)."""
    return conn.app.state.ctx


def get_settings(conn: HTTPConnection) -> ServiceSettings:
    return conn.app.state.settings


def get_jobs(conn: HTTPConnection) -> JobQueue:
    return get_context(conn).jobs


def get_datasets(conn: HTTPConnection) -> DatasetRegistry:
    return get_context(conn).datasets


def get_rig(conn: HTTPConnection) -> Rig:
    return get_context(conn).rig


def get_live(conn: HTTPConnection) -> LiveHub:
    return get_context(conn).live


def get_trash(conn: HTTPConnection) -> Trash:
    return get_context(conn).trash


def get_scene(conn: HTTPConnection) -> LiveScene:
    ctx = get_context(conn)
    if ctx.scene is None:
        if ctx.settings.viewer and ctx.starting:
            raise Unavailable("the 3D viewer is starting (with the devices): try again in a few seconds")
        if ctx.settings.viewer:
            raise Unavailable("the 3D viewer did not start: the server's log says why")
        raise Unavailable("the 3D viewer is off (the server was started with --no-viewer)")
    return ctx.scene


ContextDep = Annotated[ServiceContext, Depends(get_context)]
SettingsDep = Annotated[ServiceSettings, Depends(get_settings)]
JobsDep = Annotated[JobQueue, Depends(get_jobs)]
DatasetsDep = Annotated[DatasetRegistry, Depends(get_datasets)]
RigDep = Annotated[Rig, Depends(get_rig)]
LiveDep = Annotated[LiveHub, Depends(get_live)]
SceneDep = Annotated[LiveScene, Depends(get_scene)]
TrashDep = Annotated[Trash, Depends(get_trash)]
