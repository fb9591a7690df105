"""Device processes that never outlive their parent: start one, watch the parent from inside it, stop it.

A device process is ``python -m MODULE FD``: a fresh interpreter (never a fork: jax and our threads must
not be forked; and unlike multiprocessing's ``spawn`` it never re-runs the caller's main script), given
one end of a socket pair as ``FD`` (a :class:`multiprocessing.connection.Connection`: pickled messages).
The parent keeps the other end. In the child, :func:`watch_parent` sets a stop event when the parent
sends ``"stop"``, closes its end, or dies (the kernel closes the socket then; the parent pid changing
says the same), so a SIGKILLed recorder leaves no device process behind.

A device process may ask for a higher CPU priority (:mod:`hardware.priority`): capture must not starve
behind a training job or a busy desktop.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from hardware.errors import HardwareError

log = logging.getLogger(__name__)


def start_child(module: str) -> tuple[subprocess.Popen, Connection]:
    """Start ``python -m module FD`` and return it with this end of its socket pair."""
    ours, theirs = socket.socketpair()
    conn = Connection(ours.detach())
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL,
        )
    except BaseException:
        conn.close()
        raise
    finally:
        theirs.close()  # only the child holds that end now: its death closes the socket
    return proc, conn


def stop_child(proc: subprocess.Popen, conn: Connection | None, timeout_s: float = 5.0) -> None:
    """Ask ``proc`` to stop, then SIGTERM, then SIGKILL; close ``conn``."""
    if conn is not None:
        with contextlib.suppress(OSError):
            conn.send("stop")
    for signal_it in (None, proc.terminate, proc.kill):
        if signal_it is not None:
            signal_it()
        try:
            proc.wait(timeout_s if signal_it is None else 2.0)
            break
        except subprocess.TimeoutExpired:
            continue
    if conn is not None:
        conn.close()


def watch_parent(
    conn: Connection,
    parent_pid: int,
    stop: threading.Event,
    *,
    beat: Callable[[], None] | None = None,
    every_s: float = 0.5,
) -> None:
    """In the child: start the threads that set ``stop`` when the parent says ``"stop"``, closes the
    socket or dies, and call ``beat()`` every ``every_s`` meanwhile (a heartbeat)."""

    def listen() -> None:
        try:
            while conn.recv() != "stop":
                pass
        except (EOFError, OSError):
            pass
        stop.set()

    def watch() -> None:
        while not stop.is_set():
            if beat is not None:
                beat()
            if os.getppid() != parent_pid:  # re-parented: the parent is gone
                stop.set()
            stop.wait(every_s)

    threading.Thread(target=listen, name="device-control", daemon=True).start()
    threading.Thread(target=watch, name="device-heartbeat", daemon=True).start()


def send(conn: Connection, message: tuple[str, Any]) -> None:
    """Send ``message``; an exception that does not pickle goes as a ``HardwareError`` with its text."""
    try:
        conn.send(message)
    except Exception:
        kind, payload = message
        conn.send((kind, HardwareError(f"{type(payload).__name__}: {payload}")))


def await_message(proc: subprocess.Popen, conn: Connection, what: str, timeout_s: float) -> Any:
    """The child's first message: ``("ready", payload)`` -> payload; ``("error", exc)`` -> raises exc;
    the child exiting first or ``timeout_s`` passing raises ``DeviceDisconnected`` / ``ReadTimeout``."""
    import time

    from hardware.errors import DeviceDisconnected, ReadTimeout

    deadline = time.monotonic() + timeout_s
    exited = f"{what}: its process exited at start (code {{}}); see its messages above"
    while not conn.poll(0.05):
        if proc.poll() is not None:
            raise DeviceDisconnected(exited.format(proc.returncode))
        if time.monotonic() > deadline:
            raise ReadTimeout(f"{what}: its process did not start in {timeout_s:g} s")
    try:
        kind, payload = conn.recv()
    except EOFError:
        proc.wait(2.0)
        raise DeviceDisconnected(exited.format(proc.returncode)) from None
    if kind == "error":
        proc.wait(5.0)
        raise payload
    return payload
