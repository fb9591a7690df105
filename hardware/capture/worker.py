"""The capture process: opens one sensor by its spec, captures, and writes every frame into the ring.

Started by :class:`hardware.capture.process.ProcessSensor` as ``python -m hardware.capture.worker FD``:
a fresh interpreter (jax and the camera driver never inherit the parent's threads, and unlike
multiprocessing's ``spawn`` it never re-runs the parent's main script). ``FD`` is this end of a socket
pair; its first message says what to capture. The process outlives nothing:

- a watchdog thread blocks on the control pipe; the parent closing it (or dying: the kernel closes it
  then) ends the process, and so does the parent's pid changing (re-parented after the parent died);
- a heartbeat thread stamps the ring twice a second, so the parent tells a hung process from a quiet one.

Messages to the parent: ``("ready", info)`` once connected, ``("error", exception)`` when connecting
fails. Later faults (the sensor gives up) are written into the ring's error field before exiting.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from hardware.capture.ring import FrameRing
from hardware.errors import DeviceDisconnected, HardwareError, ReadTimeout

log = logging.getLogger(__name__)

HEARTBEAT_S = 0.5
_INFO_EVERY_S = 0.5


def _publish(ring: FrameRing, sensor: Any) -> dict[str, Any]:
    state = {"info": sensor.info.model_dump(mode="json"), "stats": sensor.stats().model_dump(mode="json")}
    ring.set_info(state)
    return state


def _watchdog(conn: Connection, parent_pid: int, stop: threading.Event, ring: FrameRing) -> None:
    """Set ``stop`` when the parent says so, closes the pipe or dies; beat the heartbeat meanwhile."""

    def listen() -> None:
        try:
            while conn.recv() != "stop":
                pass
        except (EOFError, OSError):
            pass
        stop.set()

    threading.Thread(target=listen, name="capture-control", daemon=True).start()
    while not stop.is_set():
        ring.beat(time.time(), os.getpid())
        if os.getppid() != parent_pid:
            stop.set()
        stop.wait(HEARTBEAT_S)


def _send(conn: Connection, message: tuple[str, Any]) -> None:
    try:
        conn.send(message)
    except Exception:  # an exception that does not pickle: send its text
        kind, payload = message
        conn.send((kind, HardwareError(f"{type(payload).__name__}: {payload}")))


def main(fd: int) -> None:
    """Read ``(spec, options, ring_path, parent_pid)`` from the socket ``fd``, then capture from ``spec``
    (opened with ``options``) into the ring at ``ring_path`` until told to stop."""
    conn = Connection(fd)
    spec, options, ring_path, parent_pid = conn.recv()
    logging.basicConfig(
        level=logging.WARNING, format=f"%(asctime)s capture[{spec}] %(levelname)s %(message)s"
    )
    from hardware.sensor import open_sensor

    ring = FrameRing.attach(ring_path)
    ring.unlink()  # both mappings exist now: nothing can leak the file any more
    stop = threading.Event()
    threading.Thread(
        target=_watchdog, args=(conn, parent_pid, stop, ring), name="capture-heartbeat", daemon=True
    ).start()
    try:
        sensor = open_sensor(spec, **options)
        sensor.connect()
    except BaseException as exc:
        _send(conn, ("error", exc))
        ring.set_error(f"{type(exc).__name__}: {exc}")
        sys.exit(1)
    code = 0
    try:
        state = _publish(ring, sensor)
        _send(conn, ("ready", state))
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
                _publish(ring, sensor)
    finally:
        try:
            sensor.disconnect()
        finally:
            ring.close()
    sys.exit(code)


if __name__ == "__main__":
    main(int(sys.argv[1]))
