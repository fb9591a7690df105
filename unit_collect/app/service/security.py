"""Access control for the API, the WebSockets and the 3D viewer, as one ASGI middleware so no route can
forget it.

- With a token (required when bound to anything but loopback) every ``/api``, ``/ws`` and ``/viewer``
  request (the last is viser, relayed by :mod:`unit_collect.app.service.viewer_proxy`) must carry it:
  ``Authorization: Bearer TOKEN``, ``?token=TOKEN`` or the ``unit_collect_token`` cookie. A valid
  ``?token=`` sets that cookie (HttpOnly, SameSite=Strict), so the page opened from the printed URL keeps
  working, images, WebSockets and the 3D view's iframe included, without the token in every link.
- Without a token (loopback only) the ``Host`` header must name this machine, which stops DNS-rebinding
  pages from reaching the rig through the browser.
- Always: a request that says it comes from another origin may not change state or open a WebSocket
  (no cross-site form posts, no cross-site WebSocket hijacking). Another origin is an ``Origin`` header
  naming another host and port, ``Origin: null`` (what a sandboxed iframe, a ``data:`` page or a local
  file sends: it never names this dashboard), or ``Sec-Fetch-Site: cross-site`` / ``same-site`` (the
  browser's own word that the page is not ours; another port of this machine is "same-site").
- Request bodies are capped (:class:`BodyLimit`): a body larger than the cap is refused with 413 before
  it is read, whether it announces its length or not.

Static files (the page itself holds no data) are served without a token.
"""

from __future__ import annotations

import hmac
import json
import logging
from collections.abc import Awaitable, Callable, MutableMapping
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qs, urlsplit

from unit_collect.app.service.settings import ServiceSettings, is_loopback

logger = logging.getLogger(__name__)

COOKIE_NAME = "unit_collect_token"
PROTECTED_PREFIXES = ("/api", "/ws", "/viewer")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
#: ``Sec-Fetch-Site`` values that say the request was made by a page of another origin.
FOREIGN_FETCH_SITES = frozenset({"cross-site", "same-site"})
#: The largest request body the API takes: a job config, labels with 1,000 spans and 10,000 characters of
#: notes are far below it.
MAX_BODY_BYTES = 1024 * 1024

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


def _headers(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}


def _hostname(authority: str) -> str:
    """The host part of a ``Host`` header value (``[::1]:8000`` -> ``::1``)."""
    return urlsplit(f"//{authority}").hostname or ""


def presented_token(scope: Scope) -> tuple[str | None, bool]:
    """The token a request carries and whether it came in the query string."""
    headers = _headers(scope)
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip(), False
    query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    if query.get("token"):
        return query["token"][0], True
    cookie = SimpleCookie()
    try:
        cookie.load(headers.get("cookie", ""))
    except Exception:  # a malformed cookie header is treated as no cookie
        return None, False
    morsel = cookie.get(COOKIE_NAME)
    return (morsel.value if morsel else None), False


def _with_cookie(send: Send, token: str) -> Send:
    """Wrap ``send`` so the response sets the token cookie."""
    cookie = f"{COOKIE_NAME}={token}; Path=/; HttpOnly; SameSite=Strict".encode("latin-1")

    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start":
            message["headers"] = [*message.get("headers", []), (b"set-cookie", cookie)]
        await send(message)

    return wrapped


class AccessControl:
    """ASGI middleware enforcing the rules in this module's docstring."""

    def __init__(self, app: ASGIApp, settings: ServiceSettings) -> None:
        self.app = app
        self.token = settings.token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        denial = self._check(scope)
        if denial is not None:
            status, detail = denial
            logger.info("refused %s %s: %s", scope["type"], scope.get("path"), detail)
            await send_refusal(scope, send, status, detail)
            return
        if self.token and scope["type"] == "http" and self._valid_query_token(scope):
            await self.app(scope, receive, _with_cookie(send, self.token))
            return
        await self.app(scope, receive, send)

    def _valid(self, token: str | None) -> bool:
        return (
            self.token is not None
            and token is not None
            and hmac.compare_digest(token.encode(), self.token.encode())
        )

    def _valid_query_token(self, scope: Scope) -> bool:
        token, from_query = presented_token(scope)
        return from_query and self._valid(token)

    def _check(self, scope: Scope) -> tuple[int, str] | None:
        headers = _headers(scope)
        host = headers.get("host", "")
        unsafe = scope["type"] == "websocket" or scope.get("method", "GET") not in SAFE_METHODS
        foreign = foreign_origin(headers)
        if unsafe and foreign is not None:
            return 403, f"cross-origin request from {foreign} refused"
        if not scope.get("path", "").startswith(PROTECTED_PREFIXES):
            return None
        if self.token is None:
            if host and not is_loopback(_hostname(host)):
                return 403, "this server only answers requests addressed to localhost (start it with a token)"
            return None
        token, _ = presented_token(scope)
        if not self._valid(token):
            return 401, "missing or wrong access token (Authorization: Bearer TOKEN or ?token=TOKEN)"
        return None


def foreign_origin(headers: dict[str, str]) -> str | None:
    """Who made the request, when that is a page of another origin than the one ``Host`` names; else None.

    ``Origin: null`` counts as foreign: browsers send it from sandboxed iframes and opaque origins, which
    are never this dashboard's own pages.
    """
    host = headers.get("host", "").lower()
    origin = headers.get("origin")
    if origin is not None:
        if origin.strip().lower() == "null":
            return "an opaque origin (Origin: null, e.g. a sandboxed frame)"
        if urlsplit(origin).netloc.lower() != host:
            return origin
    site = headers.get("sec-fetch-site", "").lower()
    if site in FOREIGN_FETCH_SITES:
        return f"a {site} page (Sec-Fetch-Site)"
    return None


class BodyLimit:
    """ASGI middleware: request bodies above ``max_bytes`` get 413 before they are read.

    A ``Content-Length`` above the cap is refused at once; a body without one (chunked) is read up to the
    cap and refused as soon as it goes past it. The app sees the body as usual when it fits.
    """

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") in SAFE_METHODS:
            await self.app(scope, receive, send)
            return
        length = _headers(scope).get("content-length")
        if length is not None:
            if not length.isdigit() or int(length) > self.max_bytes:
                await self._refuse(scope, send)
                return
            await self.app(scope, receive, send)  # the server delivers at most Content-Length bytes
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(scope, send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, scope: Scope, send: Send) -> None:
        detail = f"the request body is larger than {self.max_bytes / 2**20:g} MiB, the most this API takes"
        logger.info("refused %s %s: %s", scope.get("method"), scope.get("path"), detail)
        await send_refusal(scope, send, 413, detail)


async def send_refusal(scope: Scope, send: Send, status: int, detail: str) -> None:
    """Answer an HTTP request or a WebSocket handshake with ``status`` and the API's error body
    ``{"detail": detail, "errors": []}``."""
    body = json.dumps({"detail": detail, "errors": []}).encode()
    if scope["type"] == "websocket":
        # Answer the handshake with an HTTP error (the websocket.http.response extension), else close.
        if "websocket.http.response" in scope.get("extensions", {}):
            await send(
                {
                    "type": "websocket.http.response.start",
                    "status": status,
                    "headers": [(b"content-type", b"application/json")],
                }
            )
            await send({"type": "websocket.http.response.body", "body": body})
        else:
            code = 1008 if status < 500 else 1011  # policy violation, or the server cannot serve it
            await send({"type": "websocket.close", "code": code, "reason": detail[:120]})
        return
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if status == 401:
        headers.append((b"www-authenticate", b"Bearer"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
