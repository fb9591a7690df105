"""Fixtures and collection order shared by every test folder.

``slurm_cluster`` / ``slurm_cluster_session``: a real single-node SLURM cluster in a temporary folder
(tests/cluster/slurm_cluster.py; skipped with the reason where slurm-wlm/munge are missing or not root).
``device_priority``: the default device niceness for one test (the rest of the suite runs at 0).

Order: modules with a ``slow`` test are collected first, taking the test folders in turn (browser,
cluster, recorder, ...: servers and Chromium beside SLURM waits rather than four browsers at once); each
module keeps its own order. ``make test`` hands whole modules to its workers in collection order
(``--dist loadscope --no-loadscope-reorder``), so the long ones start at once and the short ones fill
the gaps, instead of one long module starting last and running alone.
"""

import os
import sys
from pathlib import Path

import pytest

# The suite's rigs run at normal priority: several simulated rigs at once at the device niceness starve
# the test browser on 2 cores (docs/recording.md, "CPU priority"). The priority tests set it themselves
# (priority_probe.device_priority), and subprocesses inherit the variable.
os.environ["UNIT_COLLECT_DEVICE_NICE"] = "0"

sys.path.insert(0, str(Path(__file__).resolve().parent / "cluster"))

from priority_probe import device_priority  # noqa: F401
from slurm_cluster import slurm_cluster, slurm_cluster_session  # noqa: F401


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    slow: dict[Path, int] = {}  # module -> its turn
    per_folder: dict[Path, int] = {}
    for item in items:
        if item.get_closest_marker("slow") and item.path not in slow:
            slow[item.path] = per_folder.get(item.path.parent, 0)
            per_folder[item.path.parent] = slow[item.path] + 1
    # Stable sort on a per-module key: modules stay whole and keep their own order.
    items.sort(key=lambda item: (0, slow[item.path]) if item.path in slow else (1, 0))
