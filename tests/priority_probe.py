"""What niceness the tests may expect: the device priority where this user may take it."""

from __future__ import annotations

import os
import subprocess
import sys

from hardware.priority import DEVICE_NICE


def expected_device_nice() -> int:
    """DEVICE_NICE where a new process of this user may go there (root, CAP_SYS_NICE, RLIMIT_NICE),
    else this process's own niceness (what hardware.priority leaves a thread at)."""
    probe = f"import os; os.setpriority(os.PRIO_PROCESS, 0, {DEVICE_NICE})"
    allowed = subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0
    return DEVICE_NICE if allowed else os.getpriority(os.PRIO_PROCESS, 0)
