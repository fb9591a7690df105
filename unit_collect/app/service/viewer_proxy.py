"""``/viewer/``: the viser 3D viewer, relayed under the dashboard's own origin and access control.

viser has no authentication of its own, so :class:`~unit_collect.app.service.scene.LiveScene` binds it to
``127.0.0.1`` only and browsers reach it through this relay: ``GET /viewer/...`` fetches viser's client
files and ``WS /viewer`` carries its WebSocket. Both sit under the ``/viewer`` prefix that
:mod:`unit_collect.app.service.security` protects like ``/api`` and ``/ws`` (token, loopback ``Host``,
same ``Origin``), and the page's iframe is same-origin, so the cookie set by ``?token=`` covers it.

One change is made to viser's page: a script that makes it render on demand is put first in its
``<head>`` (:func:`with_render_on_demand`, webapp/static/js/viewer-frame.js). No URL rewriting is
needed: viser's client opens its WebSocket at its own page's address with ``http``
turned into ``ws`` and the query and trailing slash dropped, so loaded from ``/viewer/`` it connects to
``ws://HOST:PORT/viewer``, i.e. back through here. Its protocol version travels as the WebSocket
subprotocol (``viser-vX.Y.Z``), which is passed on both ways.

Neither the token nor the browser's cookies go to viser: no request header is passed on.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

import httpx
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketState
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.typing import Subprotocol

from unit_collect.app.service.deps import SceneDep, get_scene
from unit_collect.app.service.errors import ServiceError, Unavailable
from unit_collect.app.service.scene import VIEWER_HOST
from unit_collect.app.service.security import send_refusal

logger = logging.getLogger(__name__)

VIEWER_PATH = "/viewer/"
TIMEOUT_S = 10.0
MAX_MESSAGE_BYTES = 50 * 1024 * 1024  # viser's own limit (a rendered image can be large)
UNSENDABLE_CLOSE_CODES = frozenset({1005, 1006, 1015})  # "no code", "abnormal", "TLS": never on the wire

router = APIRouter(include_in_schema=False)


class ViewerDown(ServiceError):
    """The viewer is configured but does not answer on its loopback port."""

    status = 502


def _down(port: int, exc: Exception) -> str:
    """The 502 text, also logged: viser stopped or hangs while the service runs."""
    detail = f"the 3D viewer does not answer on {VIEWER_HOST}:{port} ({type(exc).__name__}: {exc})"
    logger.warning("%s", detail)
    return detail


@router.get("/viewer")
def viewer_root() -> RedirectResponse:
    return RedirectResponse(VIEWER_PATH)


@router.get("/viewer/{path:path}")
async def viewer_file(path: str, scene: SceneDep) -> Response:
    """One of viser's client files (503 with the viewer off, 502 when viser does not answer)."""
    url = httpx.URL(scheme="http", host=VIEWER_HOST, port=scene.port, path="/" + path)
    # trust_env=False: a loopback hop never goes through the environment's HTTP proxy. Uncompressed:
    # viser's one file (~0.8 MB) already holds its code zstd-compressed, gzip would save little.
    async with httpx.AsyncClient(timeout=TIMEOUT_S, trust_env=False) as client:
        try:
            upstream = await client.get(url, headers={"accept-encoding": "identity"})
        except httpx.HTTPError as exc:
            raise ViewerDown(_down(scene.port, exc)) from exc
    content, media_type = upstream.content, upstream.headers.get("content-type")
    if media_type and media_type.startswith("text/html"):
        content = with_render_on_demand(content)
    return Response(content, status_code=upstream.status_code, media_type=media_type)


#: The one change made to viser's files: its page loads this first, so the view renders on demand.
RENDER_ON_DEMAND = b'<script src="/js/viewer-frame.js"></script>'


def with_render_on_demand(page: bytes) -> bytes:
    """viser's HTML with :data:`RENDER_ON_DEMAND` as the first thing in ``<head>`` (before viser's own
    scripts; see webapp/static/js/viewer-frame.js)."""
    head = page.find(b"<head>")
    if head < 0:
        return RENDER_ON_DEMAND + page
    return page[: head + 6] + RENDER_ON_DEMAND + page[head + 6 :]


@router.websocket("/viewer")
@router.websocket("/viewer/{path:path}")
async def viewer_socket(websocket: WebSocket) -> None:
    """Relay the browser's WebSocket to viser's, message by message, until either side closes."""
    try:
        scene = get_scene(websocket)
    except Unavailable as exc:  # --no-viewer
        await send_refusal(websocket.scope, websocket.send, exc.status, str(exc))
        return
    offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
    try:
        upstream = await connect(
            f"ws://{VIEWER_HOST}:{scene.port}/",
            subprotocols=offered or None,
            open_timeout=TIMEOUT_S,
            max_size=MAX_MESSAGE_BYTES,
            compression=None,  # as viser: its messages are already compressed
            proxy=None,
        )
    except (OSError, TimeoutError, InvalidHandshake) as exc:
        await send_refusal(websocket.scope, websocket.send, 502, _down(scene.port, exc))
        return
    async with upstream:  # closes viser's side however the relay ends
        await websocket.accept(subprotocol=upstream.subprotocol)
        await _relay(websocket, upstream)
        if websocket.client_state == WebSocketState.CONNECTED:
            await _close_like(websocket, upstream)


async def _relay(browser: WebSocket, upstream: ClientConnection) -> None:
    """Copy messages both ways; when one direction ends (a side closed), stop the other."""
    directions = {
        asyncio.create_task(_browser_to_viser(browser, upstream)),
        asyncio.create_task(_viser_to_browser(upstream, browser)),
    }
    try:
        await asyncio.wait(directions, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in directions:
            task.cancel()
        await asyncio.gather(*directions, return_exceptions=True)


async def _browser_to_viser(browser: WebSocket, upstream: ClientConnection) -> None:
    try:
        while True:
            message = await browser.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))
    except (ConnectionClosed, WebSocketDisconnect):
        return


async def _viser_to_browser(upstream: ClientConnection, browser: WebSocket) -> None:
    try:
        async for data in upstream:  # ends when viser closes
            if isinstance(data, bytes):
                await browser.send_bytes(data)
            else:
                await browser.send_text(data)
    except (ConnectionClosed, WebSocketDisconnect, OSError):
        return


async def _close_like(browser: WebSocket, upstream: ClientConnection) -> None:
    """Close the browser's side with viser's close code (e.g. 1002 for a client of another version)."""
    code, reason = upstream.close_code, upstream.close_reason or ""
    if code is None or code in UNSENDABLE_CLOSE_CODES:
        code, reason = 1011, "the 3D viewer closed the connection"
    with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError):  # the browser left meanwhile
        await browser.close(code, reason[:120])
