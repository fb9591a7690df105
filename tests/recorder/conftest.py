"""Fixtures of the recorder tests (fakes in recorder_fakes.py)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from hardware.sim.scenario import Scenario
from unit_collect.core.store import EpisodeStore


@pytest.fixture
def scenario() -> Scenario:
    return Scenario("usb_plug", seed=3, motion="pose", start_time=time.time())


@pytest.fixture
def store(tmp_path: Path) -> EpisodeStore:
    return EpisodeStore.create(tmp_path / "data.zarr")
