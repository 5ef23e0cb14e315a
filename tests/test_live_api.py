"""A bounded property-based run of the live service's API against its own OpenAPI schema
(schemathesis): generated requests to every operation must never get a server error (5xx but
the documented 503), and every answer must be valid JSON in the schema's shape where one is
documented. On a copy of the served city, live (POST /fixes takes the generated batches)."""

from __future__ import annotations

import shutil
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings

from cabbie.serve.app import create_app
from cabbie.serve.live import LiveService
from cabbie.serve.service import load_service
from test_serve import build_served_run

schemathesis = pytest.importorskip("schemathesis")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory: pytest.TempPathFactory) -> object:
    city = build_served_run(tmp_path_factory.getbasetemp())
    run = tmp_path_factory.mktemp("live-api") / "run"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("live"))
    svc = load_service(run, warm=False)
    return schemathesis.openapi.from_asgi("/openapi.json", create_app(svc, LiveService(svc)))


def test_no_server_error_and_answers_in_the_schema(api_schema: Any) -> None:
    """Every operation, 15 generated requests each (derandomized: the same every run)."""
    checks = [
        schemathesis.checks.not_a_server_error,
        schemathesis.checks.response_schema_conformance,
    ]
    operations = [op.ok() for op in api_schema.get_all_operations()]
    assert {"/route", "/routes", "/table", "/fixes", "/live"} <= {op.path for op in operations}
    for op in operations:

        @given(case=op.as_strategy())
        @settings(
            max_examples=15,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
            database=None,
        )
        def run(case: Any) -> None:
            response = case.call()
            assert response.status_code < 500 or response.status_code == 503, response.text
            case.validate_response(response, checks=checks)

        run()
