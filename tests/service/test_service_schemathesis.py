"""Property-based requests from the OpenAPI schema (schemathesis): never a 500, errors are JSON, and
successful responses match the schema. Bounded: a few examples per operation."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import response_schema_conformance, status_code_conformance
from service_helpers import make_dataset

from unit_collect.app.service.app import create_app
from unit_collect.app.service.settings import ServiceSettings

# The schema is loaded at collection time, so the app (and its data) are made at import.
_DATA = tempfile.TemporaryDirectory(prefix="unit-collect-fuzz-")
make_dataset(Path(_DATA.name) / "datasets" / "ds", ["ball", "nut", "ball"])
_APP = create_app(ServiceSettings(data_dir=Path(_DATA.name), sensor="none", mocap="none", viewer=False))
# The MJPEG stream never ends by design; it is measured by the benchmark instead.
schema = schemathesis.openapi.from_asgi("/openapi.json", _APP).exclude(path="/api/live.mjpeg")


# One test per operation, by pytest's own parametrization: each has its own id (schemathesis's own
# parametrize gives every operation the same node id, which pytest-xdist's module grouping would fold
# into one test).
OPERATIONS = [result.ok() for result in schema.get_all_operations()]


@pytest.mark.parametrize("operation", OPERATIONS, ids=[op.label for op in OPERATIONS])
def test_api_never_fails_with_a_server_error(operation) -> None:
    @given(case=operation.as_strategy())
    @settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    def check(case: schemathesis.Case) -> None:
        response = case.call(headers={"Host": "localhost"})
        where = f"{case.method} {case.formatted_path}"
        # 503 is the documented answer of a recording request when no sensor is connected.
        assert response.status_code < 500 or response.status_code == 503, f"{where}: {response.text[:300]}"
        if response.status_code >= 400:
            assert "detail" in response.json(), f"{where}: error without a JSON detail: {response.text[:200]}"
        else:
            case.validate_response(response, checks=[response_schema_conformance])
        # Every status the server answers is one the schema documents for that operation.
        case.validate_response(response, checks=[status_code_conformance])

    check()


def test_openapi_schema_is_valid() -> None:
    from openapi_spec_validator import validate

    validate(_APP.openapi())


def test_span_items_say_their_type() -> None:
    spans = _APP.openapi()["components"]["schemas"]["EpisodeInfo"]["properties"]["invalid_spans"]
    assert spans["items"] == {
        "type": "array",
        "items": {"type": "integer", "minimum": 0},
        "minItems": 2,
        "maxItems": 2,
        "description": "(start, stop) stored frames, stop exclusive",
    }
