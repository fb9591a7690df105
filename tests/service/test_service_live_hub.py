"""The live view's one-slot mailboxes: a slow viewer skips frames (latest only) and never holds up another."""

from __future__ import annotations

import asyncio

from unit_collect.app.service.hub import Viewer, pack_frame, unpack_frame


def test_a_slow_viewer_gets_only_the_newest_frame_and_the_fast_one_gets_each() -> None:
    async def scenario() -> tuple[list[list[bytes | str]], list[bytes | str], Viewer, Viewer]:
        slow, fast = Viewer(), Viewer()
        fast_got: list[list[bytes | str]] = []
        for i in range(3):
            message = pack_frame({"index": i}, b"jpeg%d" % i)
            for viewer in (slow, fast):
                viewer.offer_frame(message)
            fast_got.append(await asyncio.wait_for(fast.next(), 1.0))
        slow.offer_status('{"type": "status"}')
        return fast_got, await asyncio.wait_for(slow.next(), 1.0), slow, fast

    fast_got, slow_got, slow, fast = asyncio.run(scenario())
    assert [unpack_frame(m[0]) for m in fast_got] == [({"index": i}, b"jpeg%d" % i) for i in range(3)]
    assert fast.skipped == 0
    # The slow viewer's mailbox held one frame: the two older ones were dropped, the frame comes first.
    assert len(slow_got) == 2 and unpack_frame(slow_got[0]) == ({"index": 2}, b"jpeg2")
    assert slow_got[1] == '{"type": "status"}' and slow.skipped == 2
    assert slow.frame is None and slow.status is None  # emptied: the next wait blocks until news
