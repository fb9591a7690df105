"""``WS /ws/live``: the live tactile image (binary JPEG messages) and the recording status (JSON).

The wire format is described in :mod:`unit_collect.service.hub`. A viewer that falls behind skips
frames; closing the page only ends this connection, never the recording.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from unit_collect.service.deps import LiveDep

logger = logging.getLogger(__name__)

router = APIRouter(tags=["live"])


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
