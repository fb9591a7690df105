"""Fixtures of the service tests: a data directory with a real episode store, and the app on it.

The app runs with ``--sensor none --mocap none`` and no viewer (nothing to render): these tests are about
the API; recording with the simulated rig is exercised by tests/service/test_recording.py and the
browser tests, against a real `unit-collect serve` subprocess.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_helpers import make_dataset

from unit_collect.app.service.app import create_app
from unit_collect.app.service.settings import ServiceSettings


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data")
    make_dataset(root / "datasets" / "ds", ["ball", "ball", "nut", "nut", "ball", "nut"])
    return root


@pytest.fixture(scope="module")
def settings(data_dir: Path) -> ServiceSettings:
    return ServiceSettings(data_dir=data_dir, sensor="none", mocap="none", viewer=False)


@pytest.fixture(scope="module")
def client(settings: ServiceSettings) -> Iterator[TestClient]:
    with TestClient(create_app(settings), base_url="http://127.0.0.1", raise_server_exceptions=False) as c:
        yield c
