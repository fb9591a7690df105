"""Access control for the API, the WebSockets and the 3D viewer, as one ASGI middleware so no route can
forget it.

- With a token (required when bound to anything but loopback) every ``/api``, ``/ws`` and ``/viewer``
  request (the last is viser, relayed by :mod:`unit_collect.app.service.viewer_proxy`) must carry it:
  ``Authorization: Bearer TOKEN``, ``?token=TOKEN`` or the ``unit_collect_token`` cookie. A valid
  ``?token=`` sets that cookie (HttpOnly, SameSite=Strict), so the page opened from the printed URL keeps
  working, images, WebSockets and the 3D view's iframe included, without the token in every link.
- Without a token (loopback only) the ``Host`` header must name this machine, which stops DNS-rebinding
  pages from reaching the rig through the browser.
- Always: a request that says it comes from another origin (``Origin`` header) may not change state or
  open a WebSocket (no cross-site form posts, no cross-site WebSocket hijacking).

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
        origin = headers.get("origin")
        unsafe = scope["type"] == "websocket" or scope.get("method", "GET") not in SAFE_METHODS
        if origin and unsafe and origin != "null" and urlsplit(origin).netloc != host:
            return 403, f"cross-origin request from {origin} refused"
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
