"""The simulated Motive in a process of its own, as Motive runs on a PC of its own.

:class:`SimMotiveProcess` starts a :class:`~hardware.natnet.sim_motive.SimMotive` in
``python -m hardware.natnet.sim_process FD`` (see :mod:`hardware.capture.child`: a fresh interpreter
that never outlives its parent) and has the face :meth:`NatNetClient.for_server` needs: ``start()``,
``stop()``, ``host``, ``command_port``, ``data_port``, ``config``. The server then keeps its 120 Hz
schedule whatever the recording process does (a busy web server, a 3D view), and the client receives
over real UDP exactly as from Motive. The scenario is rebuilt in the process from the config (object,
seed, motion, start time), so it is the same truth the simulated Mini follows.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from multiprocessing.connection import Connection

from hardware.capture.child import (
    await_message,
    send,
    start_child,
    stop_child,
    watch_parent,
)
from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig
from hardware.priority import device_nice, raise_priority

log = logging.getLogger(__name__)


class SimMotiveProcess:
    """A simulated Motive configured by ``config`` in a process of its own (see the module docstring)."""

    def __init__(
        self, config: SimMotiveConfig, *, nice: int | None = None, start_timeout_s: float = 60.0
    ) -> None:
        if config.start_time is None:  # both processes must share one scenario start
            import time

            config = config.model_copy(update={"start_time": time.time()})
        self.config = config
        self.nice = device_nice() if nice is None else nice
        self.start_timeout_s = start_timeout_s
        self.command_port = config.command_port
        self.data_port = config.data_port
        self._proc = None
        self._conn: Connection | None = None

    @property
    def host(self) -> str:
        return self.config.host

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> SimMotiveProcess:
        """Start the process and wait until the server is bound (raises its ``OSError`` if not)."""
        if self.running:
            return self
        proc, conn = start_child("hardware.natnet.sim_process")
        try:
            conn.send((self.config.model_dump(mode="json"), os.getpid(), self.nice))
            self.command_port, self.data_port = await_message(
                proc, conn, "simulated Motive", self.start_timeout_s
            )
        except BaseException:
            stop_child(proc, conn)
            raise
        self._proc, self._conn = proc, conn
        return self

    def stop(self) -> None:
        """Stop the server and its process (safe to call twice)."""
        proc, conn, self._proc, self._conn = self._proc, self._conn, None, None
        if proc is not None:
            stop_child(proc, conn)


def main(fd: int) -> None:
    """Read ``(config, parent_pid, nice)`` from the socket ``fd`` and serve until told to stop."""
    conn = Connection(fd)
    fields, parent_pid, nice = conn.recv()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s sim-motive %(levelname)s %(message)s")
    stop = threading.Event()
    watch_parent(conn, parent_pid, stop)
    raise_priority(nice)
    try:
        motive = SimMotive(SimMotiveConfig(**fields)).start()
    except BaseException as exc:
        send(conn, ("error", exc))
        sys.exit(1)
    send(conn, ("ready", (motive.command_port, motive.data_port)))
    stop.wait()
    motive.stop()


if __name__ == "__main__":
    main(int(sys.argv[1]))
