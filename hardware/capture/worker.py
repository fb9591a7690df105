"""The capture process: opens one sensor by its spec, captures, and writes every frame into the ring.

Started by :class:`hardware.capture.process.ProcessSensor` as ``python -m hardware.capture.worker FD``
(see :mod:`hardware.capture.child`: a fresh interpreter that never outlives its parent). Its first
message says what to capture; it asks for the device priority, opens and connects the sensor, and answers
``("ready", state)`` or ``("error", exception)``. Then it copies every frame into the ring and
republishes the sensor's info and stats twice a second; the heartbeat thread stamps the ring, so the
parent tells a hung process from a quiet one. A sensor that gives up has its reason written into the
ring before the process exits.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from hardware.capture.child import send, watch_parent
from hardware.capture.ring import FrameRing
from hardware.errors import DeviceDisconnected, ReadTimeout
from hardware.priority import raise_priority

log = logging.getLogger(__name__)

_INFO_EVERY_S = 0.5


def _publish(ring: FrameRing, sensor: Any, nice: int) -> dict[str, Any]:
    state = {
        "info": sensor.info.model_dump(mode="json"),
        "stats": sensor.stats().model_dump(mode="json"),
        "nice": nice,
    }
    ring.set_info(state)
    return state


def main(fd: int) -> None:
    """Read ``(spec, options, ring_path, parent_pid, nice)`` from the socket ``fd``, then capture from
    ``spec`` (opened with ``options``) into the ring at ``ring_path`` until told to stop."""
    conn = Connection(fd)
    spec, options, ring_path, parent_pid, nice = conn.recv()
    logging.basicConfig(
        level=logging.WARNING, format=f"%(asctime)s capture[{spec}] %(levelname)s %(message)s"
    )
    logging.getLogger("hardware").setLevel(logging.INFO)
    from hardware.sensor import open_sensor

    ring = FrameRing.attach(ring_path)
    ring.unlink()  # both mappings exist now: nothing can leak the file any more
    stop = threading.Event()
    watch_parent(conn, parent_pid, stop, beat=lambda: ring.beat(time.time(), os.getpid()))
    nice = raise_priority(nice)
    try:
        sensor = open_sensor(spec, **options)
        sensor.connect()
    except BaseException as exc:
        send(conn, ("error", exc))
        ring.set_error(f"{type(exc).__name__}: {exc}")
        sys.exit(1)
    code = 0
    try:
        send(conn, ("ready", _publish(ring, sensor, nice)))
        next_info = time.monotonic() + _INFO_EVERY_S
        written = -1  # index of the last frame put in the ring
        while not stop.is_set():
            try:
                sensor.read(timeout_ms=250)  # wait for a new frame, then take every one since the last
                frames = sensor.read_since(written)
            except ReadTimeout:
                frames = []
            except DeviceDisconnected as exc:
                ring.set_error(str(exc))
                code = 3
                break
            for frame in frames:
                ring.write(frame)
                written = frame.index
            if time.monotonic() >= next_info:
                next_info = time.monotonic() + _INFO_EVERY_S
                _publish(ring, sensor, nice)
    finally:
        try:
            sensor.disconnect()
        finally:
            ring.close()
    sys.exit(code)


if __name__ == "__main__":
    main(int(sys.argv[1]))
