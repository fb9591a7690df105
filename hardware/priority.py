"""CPU priority for the parts of a recording that must not wait: device processes and a few threads.

On a 2-core lab machine the rig shares the CPU with the dashboard, a browser drawing the 3D view and a
training job. Capture processes (a camera's decode, the simulator's rendering), the simulated Motive and
the processes that run a rig (``serve``, ``record``: every thread, since a raised thread still waits for
the GIL that a normal one holds) ask for the device niceness (:func:`device_nice`), and so do the NatNet
receiver and the recorder's tick and writer threads wherever they run; training jobs run at a higher
niceness (``unit_collect.app.jobs.local``). What each asks for is bounded by its frame rate, so one rig
leaves the rest of the machine its share.

The device niceness is :data:`DEFAULT_DEVICE_NICE` unless ``UNIT_COLLECT_DEVICE_NICE`` says otherwise
(read when a process or thread asks, so a child inherits it): ``0`` runs a rig like everything else,
for a machine that runs several simulated rigs at once (the test suite does) or wants the browser
first. The simulated Mini's renderer needs about 0.6 of a core at 240x320: two of them at -10 leave a
browser on 2 cores almost nothing.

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
DEFAULT_DEVICE_NICE = -10
#: The environment variable that overrides it (an integer from -20 to 19).
DEVICE_NICE_ENV = "UNIT_COLLECT_DEVICE_NICE"

_HINT = "allow it with an RLIMIT_NICE line in /etc/security/limits.conf, e.g. '@video - nice {nice}'"
_refused = threading.Event()  # said once per process


def _say_once(message: str) -> None:
    if not _refused.is_set():
        _refused.set()
        log.info(message)


def _ask(who: int, nice: int) -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, who, nice)
    except OSError as exc:
        hint = _HINT.format(nice=nice)
        _say_once(f"running at normal priority (niceness {nice} not allowed: {exc.strerror}); {hint}")


def device_nice() -> int:
    """The niceness device processes and recording threads ask for: ``$UNIT_COLLECT_DEVICE_NICE``, else
    :data:`DEFAULT_DEVICE_NICE`. Raises ``ValueError`` naming the variable when it is not -20..19."""
    raw = os.environ.get(DEVICE_NICE_ENV, "").strip()
    if not raw:
        return DEFAULT_DEVICE_NICE
    try:
        nice = int(raw)
    except ValueError:
        nice = None
    if nice is None or not -20 <= nice <= 19:
        raise ValueError(f"{DEVICE_NICE_ENV}={raw!r}: a niceness is an integer from -20 to 19")
    return nice


def raise_priority(nice: int | None) -> int:
    """Ask for niceness ``nice`` for this process (``None``: leave it); returns the niceness it has.

    On Linux this sets the calling thread's niceness, which the threads and processes it starts later
    inherit: call it before starting them."""
    if nice is not None and nice != os.getpriority(os.PRIO_PROCESS, 0):
        _ask(0, nice)
    return os.getpriority(os.PRIO_PROCESS, 0)


def raise_thread_priority(nice: int | None = None) -> int | None:
    """Ask for niceness ``nice`` (``None``: :func:`device_nice`) for the calling thread only (Linux);
    returns its niceness, ``None`` where threads have none of their own. For the threads of a busy
    process that must not wait."""
    if sys.platform != "linux":
        return None
    tid = threading.get_native_id()
    if nice is None:
        try:
            nice = device_nice()
        except ValueError as exc:  # a recording thread carries on at its priority; the CLIs refuse it
            _say_once(f"{exc}; running at normal priority")
            return os.getpriority(os.PRIO_PROCESS, tid)
    if nice != os.getpriority(os.PRIO_PROCESS, tid):
        _ask(tid, nice)
    return os.getpriority(os.PRIO_PROCESS, tid)
