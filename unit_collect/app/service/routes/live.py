"""``WS /ws/live``: the live tactile image (binary JPEG messages) and the recording status (JSON);
``GET /api/live.mjpeg``: the same images as an MJPEG stream.

The wire format is described in :mod:`unit_collect.app.service.hub`. A viewer that falls behind skips
frames; closing the page only ends this connection, never the recording.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import StreamingResponse

from unit_collect.app.service.deps import LiveDep
from unit_collect.app.service.errors import responses
from unit_collect.app.service.hub import unpack_frame

logger = logging.getLogger(__name__)

router = APIRouter(tags=["live"], responses=responses(503))


@router.websocket("/ws/live")
async def live(websocket: WebSocket, hub: LiveDep) -> None:
    await websocket.accept()
    viewer = hub.subscribe()
    # The browser sends nothing we need; reading detects its disconnect promptly.
    reader = asyncio.create_task(_drain(websocket))
    try:
        while not reader.done():
            next_items = asyncio.create_task(viewer.next())
            await asyncio.wait({next_items, reader}, return_when=asyncio.FIRST_COMPLETED)
            if not next_items.done():
                next_items.cancel()
                break
            for item in next_items.result():
                if isinstance(item, bytes):
                    await websocket.send_bytes(item)
                else:
                    await websocket.send_text(item)
                viewer.sent += 1
    except (WebSocketDisconnect, RuntimeError):
        pass  # the browser went away mid-send
    finally:
        hub.unsubscribe(viewer)
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await reader


async def _drain(websocket: WebSocket) -> None:
    with contextlib.suppress(WebSocketDisconnect, RuntimeError):
        while True:
            await websocket.receive()


MJPEG_BOUNDARY = "unitcollectframe"


@router.get(
    "/api/live.mjpeg",
    response_class=StreamingResponse,
    responses={200: {"content": {f"multipart/x-mixed-replace; boundary={MJPEG_BOUNDARY}": {}}}},
)
async def live_mjpeg(hub: LiveDep) -> StreamingResponse:
    """The live image as MJPEG (for an ``<img>`` or a video tool), measured against the WebSocket in
    `unit-collect bench dashboard`. Each part carries ``X-Capture-Time`` (host epoch seconds)."""
    viewer = hub.subscribe()

    async def parts() -> AsyncIterator[bytes]:
        try:
            while True:
                for item in await viewer.next():
                    if isinstance(item, bytes):
                        header, jpeg = unpack_frame(item)
                        yield (
                            (
                                f"--{MJPEG_BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                f"Content-Length: {len(jpeg)}\r\nX-Capture-Time: {header['t']:.6f}\r\n\r\n"
                            ).encode()
                            + jpeg
                            + b"\r\n"
                        )
        finally:
            hub.unsubscribe(viewer)

    return StreamingResponse(parts(), media_type=f"multipart/x-mixed-replace; boundary={MJPEG_BOUNDARY}")
