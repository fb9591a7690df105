"""CPU priority for the parts of a recording that must not wait: device processes and a few threads.

On a 2-core lab machine the rig shares the CPU with the dashboard, a browser drawing the 3D view and a
training job. Capture processes (a camera's decode, the simulator's rendering), the simulated Motive and
the processes that run a rig (``serve``, ``record``: every thread, since a raised thread still waits for
the GIL that a normal one holds) ask for niceness :data:`DEVICE_NICE`, and so do the NatNet receiver and
the recorder's tick and writer threads wherever they run; training jobs run at a higher niceness
(``unit_collect.app.jobs.local``). What each asks for is bounded by its frame rate, so together they
leave the rest of the machine its share.

Below niceness 0 needs root, ``CAP_SYS_NICE`` or an ``RLIMIT_NICE`` allowance
(``/etc/security/limits.conf``: ``@video - nice -10``); without it everything runs at normal priority
and the process says so once. On Linux niceness is per thread, so a thread can ask for itself
(:func:`raise_thread_priority`); elsewhere only whole processes can.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

log = logging.getLogger(__name__)

#: Niceness device processes and the recording threads ask for (0 = normal; negative = before others).
DEVICE_NICE = -10

_HINT = "allow it with an RLIMIT_NICE line in /etc/security/limits.conf, e.g. '@video - nice {nice}'"
_refused = threading.Event()  # said once per process


def _ask(who: int, nice: int) -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, who, nice)
    except OSError as exc:
        if not _refused.is_set():
            _refused.set()
            log.info(
                "running at normal priority (niceness %d not allowed: %s); %s",
                nice,
                exc.strerror,
                _HINT.format(nice=nice),
            )


def raise_priority(nice: int | None) -> int:
    """Ask for niceness ``nice`` for this process (``None``: leave it); returns the niceness it has.

    On Linux this sets the calling thread's niceness, which the threads and processes it starts later
    inherit: call it before starting them."""
    if nice is not None and nice != os.getpriority(os.PRIO_PROCESS, 0):
        _ask(0, nice)
    return os.getpriority(os.PRIO_PROCESS, 0)


def raise_thread_priority(nice: int | None = DEVICE_NICE) -> int | None:
    """Ask for niceness ``nice`` for the calling thread only (Linux); returns its niceness, ``None``
    where threads have none of their own. For the threads of a busy process that must not wait."""
    if sys.platform != "linux":
        return None
    tid = threading.get_native_id()
    if nice is not None and nice != os.getpriority(os.PRIO_PROCESS, tid):
        _ask(tid, nice)
    return os.getpriority(os.PRIO_PROCESS, tid)
