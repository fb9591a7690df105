"""Every error the API returns is JSON ``{"detail": "...", "errors": [...]}`` with a 4xx status.

Library exceptions (store, splits, jobs, devices, training configs) are mapped to status codes here, in
one table, so routes simply let them propagate. Anything unforeseen becomes a logged 500 whose body
names the error class but carries no traceback.
"""

from __future__ import annotations

import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount

from hardware.errors import DeviceNotFound, HardwareError
from training.config import ConfigError
from unit_collect.app.jobs import JobError, UnknownJob
from unit_collect.app.service.paths import UnsafePath
from unit_collect.core.names import PATH_NAME_HELP, PATH_NAME_PATTERN

logger = logging.getLogger(__name__)

#: FastAPI's detail for a body it cannot parse (it raises HTTPException(400) with this text).
BODY_PARSE_DETAIL = "There was an error parsing the body"


class ErrorResponse(BaseModel):
    """Body of every error response."""

    detail: str = Field(description="What went wrong, in words.")
    errors: list[dict[str, Any]] = Field(default_factory=list, description="Per-field problems (loc, msg).")


#: What each error status means, for the OpenAPI schema (every operation lists the ones it can answer).
STATUS_TEXT = {
    400: "Unreadable request (a name that leaves the data directory, a body that is not JSON).",
    401: "Missing or wrong access token (servers started with a token).",
    403: "Refused: a request from another site, or a Host that is not this machine.",
    404: "No such dataset, episode, split, job or file.",
    405: "Method not allowed on this path (see Allow).",
    409: "Not possible in the current state (recording, a frozen split, a job that is running).",
    413: "Request body over the cap.",
    422: "Invalid input: errors lists each field.",
    503: "A device or the 3D viewer this request needs is not available.",
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses`` of an operation or router for these error statuses (body: :class:`ErrorResponse`)."""
    return {code: {"model": ErrorResponse, "description": STATUS_TEXT[code]} for code in codes}


#: Every operation can answer these (access control, the body cap, validation, methods).
COMMON_ERRORS = (400, 401, 403, 405, 413, 422)


class ServiceError(RuntimeError):
    """An operation the service refuses in its current state; ``status`` is the HTTP code.

    ``errors`` are per-field problems (``{"loc", "msg"}``) when the refusal is about named fields.
    """

    status = 409

    def __init__(self, detail: str, errors: list[dict[str, Any]] | None = None) -> None:
        super().__init__(detail)
        self.errors = list(errors or [])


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
    from unit_collect.core.store import errors as store_errors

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
    from unit_collect.core.splits import NoSavedSplit, SplitError

    table += [(NoSavedSplit, 404), (SplitError, 422)]
    return table


#: Pydantic's phrases, in the dashboard's words (first match wins; applied to every message).
_WORDS: list[tuple[re.Pattern[str], str]] = [
    (re.compile(p), r)
    for p, r in [
        (r"^(Value error|Assertion failed), ", ""),
        (r"^Field required$", "required"),
        (r"^Extra inputs are not permitted$", "is not a field of this request (check its spelling)"),
        (r"^String should have at least 1 character$", "must not be empty"),
        (r"^String should have at most (\d+) characters?$", r"is too long (at most \1 characters)"),
        (r"^List should have at most (\d+) items? after validation, not (\d+)$", r"has \2 items, at most \1"),
        (r"^Input should be a valid integer.*$", "must be a whole number"),
        (r"^Input should be a valid string$", "must be text"),
        (r"^Input should be a valid number.*$", "must be a number"),
        (r"^Input should be a valid boolean.*$", "must be true or false"),
        (r"^Input should be a valid list$", "must be a list"),
        (r"^Input should be (an? |)", "must be "),
    ]
]
#: pattern -> what it asks for, for "String should match pattern '...'" (the regex means nothing to a user).
_PATTERN_WORDS = {PATH_NAME_PATTERN: f"use {PATH_NAME_HELP}"}


def in_words(error: dict[str, Any]) -> str:
    """The message of one pydantic error as the dashboard says it (no regex, no "Value error,")."""
    msg = str(error.get("msg", ""))
    if error.get("type") == "string_pattern_mismatch":
        pattern = str((error.get("ctx") or {}).get("pattern", ""))
        return _PATTERN_WORDS.get(pattern, "is not in a form this field accepts")
    for regex, replacement in _WORDS:
        if regex.search(msg):
            return regex.sub(replacement, msg, count=1)
    return msg


def _is_branch(part: Any) -> bool:
    """A union branch pydantic puts into ``loc`` (``constrained-int``, ``function-after[...]``)."""
    return isinstance(part, str) and ("[" in part or part in _BRANCH_NAMES)


_BRANCH_NAMES = frozenset(
    {"int", "str", "float", "bool", "list", "dict", "constrained-int", "constrained-str"}
)


def _loc(loc: tuple[Any, ...] | list[Any]) -> str:
    return ".".join(str(p) for p in loc if not _is_branch(p))


def _problem(error: dict[str, Any], prefix: tuple[Any, ...] = ()) -> dict[str, str]:
    """One ``{"loc", "msg"}`` of a pydantic error. Malformed JSON reports ``(body, offset)``: the offset
    is a character position in the body, not a field, so it goes into the message."""
    loc = tuple(error.get("loc", ()))
    if error.get("type") == "json_invalid" and len(loc) == 2 and isinstance(loc[1], int):
        reason = (error.get("ctx") or {}).get("error")
        return {
            "loc": _loc(loc[:1]),
            "msg": f"malformed JSON at position {loc[1]}" + (f": {reason}" if reason else ""),
        }
    return {"loc": _loc(prefix + loc), "msg": in_words(error)}


def _problems(errors: list[Any], prefix: tuple[Any, ...] = ()) -> list[dict[str, str]]:
    """One problem per field: the branches of a union that all failed become one "or" message
    (``class_label: must be a whole number or must be text``)."""
    merged: dict[str, list[str]] = {}
    for error in errors:
        problem = _problem(dict(error), prefix)
        messages = merged.setdefault(problem["loc"], [])
        if problem["msg"] not in messages:
            messages.append(problem["msg"])
    return [{"loc": loc, "msg": " or ".join(msgs)} for loc, msgs in merged.items()]


def _summary(problems: list[dict[str, str]]) -> str:
    return "; ".join(f"{p['loc']}: {p['msg']}" for p in problems[:5]) or "invalid request"


def validation_body(exc: RequestValidationError) -> dict[str, Any]:
    """A readable 422 body: one line per bad field, e.g. ``body.config.trainer.steps: ...``."""
    problems = _problems(list(exc.errors()))
    return {"detail": f"invalid request: {_summary(problems)}", "errors": problems}


def invalid_fields(exc: ValidationError, prefix: tuple[Any, ...] = ("body",)) -> Invalid:
    """A 422 :class:`Invalid` for a pydantic error raised past the request parsing (e.g. by the store's
    metadata model): the same ``errors`` list as a request body error, never pydantic's raw dump."""
    problems = _problems(list(exc.errors()), prefix)
    return Invalid(f"invalid request: {_summary(problems)}", errors=problems)


def invalid_config(exc: ConfigError, prefix: str = "body.config") -> Invalid:
    """A 422 :class:`Invalid` for a training config error. ``validate_config`` lists one bad field a line
    (``  trainer.steps: Input should be ...``) under an ``invalid Model:`` header; other config errors
    (unknown preset, a path override) are one message about the whole config."""
    text = str(exc)
    head, _, rest = text.partition("\n")
    problems = []
    if head.startswith("invalid ") and rest:
        for line in rest.splitlines():
            loc, sep, msg = line.strip().partition(": ")
            if sep:
                words = in_words({"msg": msg})
                problems.append({"loc": f"{prefix}.{loc}" if loc != "<root>" else prefix, "msg": words})
    if not problems:
        problems = [{"loc": prefix, "msg": text}]
    return Invalid(f"invalid job config: {_summary(problems)}", errors=problems)


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")
STATIC_METHODS = "GET, HEAD"


def allowed_methods(app: FastAPI, path: str) -> list[str]:
    """The methods the API's routes answer on ``path`` (the static pages' mount left out)."""
    allowed = []
    for method in METHODS:
        scope = {"type": "http", "path": path, "method": method, "root_path": ""}
        for route in app.router.routes:
            if isinstance(route, Mount) and route.path == "":  # the static pages under "/"
                continue
            if route.matches(scope)[0] == Match.FULL:
                allowed.append(method)
                break
    return allowed


def _method_not_allowed(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    """A 405 with ``Allow``; a method on an API path that does not exist at all is a 404.

    Without this the static pages mounted at ``/`` answer any unknown method with a bare 405 (no
    ``Allow``), even on ``/api`` paths that exist with other methods."""
    path = request.url.path
    if not path.startswith(("/api/", "/ws/")):
        allow = STATIC_METHODS
    else:
        methods = allowed_methods(request.app, path)
        if not methods:
            detail = str(exc.detail) if exc.status_code == 404 and exc.detail != "Not Found" else ""
            return JSONResponse(
                status_code=404, content={"detail": detail or f"no API path {path}", "errors": []}
            )
        allow = ", ".join(methods)
    detail = f"{request.method} is not allowed on {path}: use {allow}"
    return JSONResponse(status_code=405, content={"detail": detail, "errors": []}, headers={"Allow": allow})


def install(app: FastAPI) -> None:
    """Register the JSON error handlers on ``app``."""
    table = _status_table()

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content=validation_body(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # The static pages' mount answers what no API route matched: 405 for a method it does not
        # serve, 404 for a GET of an API path that has only other methods. Both get the API's answer.
        if exc.status_code == 405 or (exc.status_code == 404 and request.url.path.startswith("/api/")):
            return _method_not_allowed(request, exc)
        detail = str(exc.detail)
        errors: list[dict[str, Any]] = []
        if exc.status_code == 400 and detail == BODY_PARSE_DETAIL:
            # FastAPI's answer to a body it could not decode at all (e.g. JSON nested too deep).
            detail = "the request body could not be read as JSON (nested too deep, or not JSON)"
            errors = [{"loc": "body", "msg": detail}]
        return JSONResponse(
            status_code=exc.status_code, content={"detail": detail, "errors": errors}, headers=exc.headers
        )

    async def _mapped(request: Request, exc: Exception) -> JSONResponse:
        status = (
            exc.status if isinstance(exc, ServiceError) else next(c for k, c in table if isinstance(exc, k))
        )
        errors = exc.errors if isinstance(exc, ServiceError) else []
        return JSONResponse(status_code=status, content={"detail": str(exc), "errors": errors})

    # One handler per class (not one for Exception): these are answered without a logged traceback.
    for cls in [ServiceError, *(k for k, _ in table)]:
        app.add_exception_handler(cls, _mapped)

    @app.exception_handler(Exception)
    async def _any(request: Request, exc: Exception) -> JSONResponse:
        logger.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(
            status_code=500, content={"detail": f"internal error ({type(exc).__name__})", "errors": []}
        )
