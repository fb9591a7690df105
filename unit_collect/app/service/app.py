"""The FastAPI application: :func:`create_app` wires settings, access control, routers and static pages.

Everything stateful (job queue, sensor and mocap, recorder, live hub, 3D viewer) is built in the
lifespan by :class:`~unit_collect.app.service.context.ServiceContext` and closed on shutdown, so an app can
be created (e.g. to read its OpenAPI schema) without touching hardware.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from unit_collect.app.service import errors, viewer_proxy
from unit_collect.app.service.context import ServiceContext
from unit_collect.app.service.routes import (
    datasets,
    episodes,
    health,
    job_views,
    jobs,
    live,
    recording,
    splits,
    viewer,
)
from unit_collect.app.service.security import AccessControl, BodyLimit
from unit_collect.app.service.settings import ServiceSettings
from webapp import STATIC_DIR

logger = logging.getLogger(__name__)

API_DESCRIPTION = """REST API of the UniT Collect dashboard (see docs/dashboard.md).

Live data: `WS /ws/live` (binary JPEG frames with a JSON header, JSON pose/health messages) and
`WS /ws/jobs/{job_id}` (log, metrics and progress of a training job). The 3D viewer (viser) is relayed
at `/viewer/`. With a token, send `Authorization: Bearer TOKEN` (or `?token=TOKEN`)."""


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """The dashboard app for ``settings`` (default: from the environment, ``UNIT_COLLECT_*``)."""
    settings = settings or ServiceSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        ctx = ServiceContext.open(settings)
        app.state.ctx = ctx
        try:
            await ctx.live.start()
            ctx.start_devices()
            logger.info("dashboard ready (data directory %s)", settings.data_dir.resolve())
            yield
        finally:
            await ctx.live.stop()
            ctx.close()

    app = FastAPI(
        title="UniT Collect",
        version="0.1.0",
        description=API_DESCRIPTION,
        lifespan=lifespan,
        responses=errors.responses(*errors.COMMON_ERRORS),
    )
    app.state.settings = settings
    app.add_middleware(BodyLimit)
    app.add_middleware(AccessControl, settings=settings)  # outermost: refuses before the body is read
    errors.install(app)
    for module in (
        health,
        datasets,
        episodes,
        recording,
        splits,
        job_views,
        jobs,
        viewer,
        live,
        viewer_proxy,
    ):
        app.include_router(module.router)

    app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="static")
    return app
