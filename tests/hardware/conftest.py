"""Fixtures of the tactile-sensor tests (fakes in hardware_fakes.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hardware_fakes import FakeSysfs


@pytest.fixture
def fake_sysfs(tmp_path: Path) -> FakeSysfs:
    return FakeSysfs(tmp_path)
