"""Every error the API returns is JSON ``{"detail": "...", "errors": [...]}`` with a 4xx status.

Library exceptions (store, splits, jobs, devices, training configs) are mapped to status codes here, in
one table, so routes simply let them propagate. Anything unforeseen becomes a logged 500 whose body
names the error class but carries no traceback.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from hardware.errors import DeviceNotFound, HardwareError
from training.config import ConfigError
from unit_collect.jobs import JobError, UnknownJob
from unit_collect.service.paths import UnsafePath

logger = logging.getLogger(__name__)


class ErrorResponse(BaseModel):
    """Body of every error response."""

    detail: str = Field(description="What went wrong, in words.")
    errors: list[dict[str, Any]] = Field(default_factory=list, description="Per-field problems (loc, msg).")


class ServiceError(RuntimeError):
    """An operation the service refuses in its current state; ``status`` is the HTTP code."""

    status = 409


class NotFound(ServiceError, LookupError):
    status = 404


class Conflict(ServiceError):
    status = 409


class Invalid(ServiceError, ValueError):
    """A request that is well-formed but not possible for this data (e.g. trim past the end)."""

    status = 422


class Unavailable(ServiceError):
    """A device the request needs is not connected."""

    status = 503


def _status_table() -> list[tuple[type[BaseException], int]]:
    """Exception class -> HTTP status; the first match wins, so subclasses come first."""
    table: list[tuple[type[BaseException], int]] = [
        (UnsafePath, 400),
        (UnknownJob, 404),
        (JobError, 409),
        (ConfigError, 422),
        (DeviceNotFound, 503),
        (HardwareError, 503),
    ]
    from unit_collect.store import errors as store_errors

    table += [
        (store_errors.NotAStoreError, 404),
        (store_errors.EpisodeNotFoundError, 404),
        (store_errors.StoreExistsError, 409),
        (store_errors.StoreLockedError, 409),
        (store_errors.ReadOnlyStoreError, 409),
        (store_errors.FrameError, 422),
        (store_errors.IncompatibleStoreError, 422),
        (store_errors.DiskFullError, 507),
        (store_errors.StoreError, 409),
    ]
    from unit_collect.splits import NoSavedSplit, SplitError

    table += [(NoSavedSplit, 404), (SplitError, 422)]
    return table


def _loc(loc: tuple[Any, ...] | list[Any]) -> str:
    return ".".join(str(p) for p in loc)


def validation_body(exc: RequestValidationError) -> dict[str, Any]:
    """A readable 422 body: one line per bad field, e.g. ``body.config.trainer.steps: ...``."""
    problems = [{"loc": _loc(e.get("loc", ())), "msg": str(e.get("msg", ""))} for e in exc.errors()]
    summary = "; ".join(f"{p['loc']}: {p['msg']}" for p in problems[:5]) or "invalid request"
    return {"detail": f"invalid request: {summary}", "errors": problems}


def install(app: FastAPI) -> None:
    """Register the JSON error handlers on ``app``."""
    table = _status_table()

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content=validation_body(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(
            status_code=exc.status_code, content={"detail": str(exc.detail)}, headers=exc.headers
        )

    async def _mapped(request: Request, exc: Exception) -> JSONResponse:
        status = (
            exc.status if isinstance(exc, ServiceError) else next(c for k, c in table if isinstance(exc, k))
        )
        return JSONResponse(status_code=status, content={"detail": str(exc)})

    # One handler per class (not one for Exception): these are answered without a logged traceback.
    for cls in [ServiceError, *(k for k, _ in table)]:
        app.add_exception_handler(cls, _mapped)

    @app.exception_handler(Exception)
    async def _any(request: Request, exc: Exception) -> JSONResponse:
        logger.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(status_code=500, content={"detail": f"internal error ({type(exc).__name__})"})
