"""Fixtures shared by every test folder.

``slurm_cluster`` / ``slurm_cluster_session``: a real single-node SLURM cluster in a temporary folder
(tests/cluster/slurm_cluster.py; skipped with the reason where slurm-wlm/munge are missing or not root).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent / "cluster"))

from slurm_cluster import slurm_cluster, slurm_cluster_session  # noqa: F401
