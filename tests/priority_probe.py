"""What niceness the priority tests may expect: the default device priority where this user may take it."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hardware.priority import DEFAULT_DEVICE_NICE, DEVICE_NICE_ENV


def expected_device_nice() -> int:
    """DEFAULT_DEVICE_NICE where a new process of this user may go there (root, CAP_SYS_NICE,
    RLIMIT_NICE), else this process's own niceness (what hardware.priority leaves a thread at)."""
    probe = f"import os; os.setpriority(os.PRIO_PROCESS, 0, {DEFAULT_DEVICE_NICE})"
    allowed = subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0
    return DEFAULT_DEVICE_NICE if allowed else os.getpriority(os.PRIO_PROCESS, 0)


@pytest.fixture
def device_priority(monkeypatch: pytest.MonkeyPatch) -> int:
    """The default device niceness for this test (tests/conftest.py sets 0 for the rest of the suite);
    gives the niceness a device process or thread should end up at."""
    monkeypatch.delenv(DEVICE_NICE_ENV)
    return expected_device_nice()
