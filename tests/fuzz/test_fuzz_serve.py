"""Property: whatever the service's own OpenAPI schema allows (and junk beside it), no request
gets a 5xx, and every refusal has the documented shape (a short ``message`` and ``detail``).

Bodies are drawn from the schema of each POST endpoint (the schema ``/openapi.json`` serves, its
references resolved; ``fuzz/openapi.py``), mixed with valid requests whose fields are replaced by
any JSON, and with any JSON at all; the GET endpoints get drawn path and query values. A bad
option of ``cabbie serve`` is one clear line.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st

from cabbie.serve.app import create_app
from cabbie.serve.service import Service, load_service
from fuzz.cases29 import DAY, serve_option_verdict
from fuzz.formats import FUZZ
from fuzz.openapi import from_schema, resolve
from fuzz.options import junk, number
from test_serve import build_served_run

pytestmark = pytest.mark.slow  # the served run is shared with tests/test_serve.py


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_served_run(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def served(run: Path) -> Service:
    return load_service(run)


@pytest.fixture(scope="module")
def client(served: Service) -> TestClient:
    return TestClient(create_app(served), raise_server_exceptions=False)


def body_schema(spec: dict[str, Any], path: str) -> dict[str, Any]:
    schema = spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
    out: dict[str, Any] = resolve(spec, schema)
    return out


json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=3),
    max_leaves=8,
)  # fmt: skip


def valid(s: Service) -> dict[str, Any]:
    rows, cols = s.usable.nonzero()
    lon, lat = s.grid.cell_center(rows[[0, -1]], cols[[0, -1]])
    return {
        "origin": {"lon": float(lon[0]), "lat": float(lat[0])},
        "destination": {"lon": float(lon[1]), "lat": float(lat[1])},
        "depart": f"{DAY}T09:10:00",
    }


def check(res: Any, what: str) -> None:
    assert res.status_code < 500, f"{what}: {res.status_code} {res.text[:300]}"
    if res.status_code >= 400:
        body = res.json()
        assert isinstance(body.get("message"), str) and body["message"], (what, res.text[:300])
        assert isinstance(body.get("detail"), list), (what, res.text[:300])
        assert len(res.content) < 20_000, (what, len(res.content))


@pytest.mark.parametrize("path", ["/route", "/routes"])
def test_any_body_the_schema_allows_is_answered_or_refused_with_a_4xx(
    client: TestClient, served: Service, path: str
) -> None:
    spec = client.get("/openapi.json").json()
    base = valid(served)
    good = base if path == "/route" else {"pairs": [base], "depart": base["depart"]}
    field = st.sampled_from(sorted(set(good) | {"method", "compare", "geometry", "extra"}))
    mutated = st.builds(lambda k, v: {**good, k: v}, field, json_values)

    @FUZZ
    @given(from_schema(body_schema(spec, path)) | mutated | json_values)  # batches of <= 5
    def fuzz(body: Any) -> None:
        check(client.post(path, content=json.dumps(body)), f"{path} {json.dumps(body)[:200]}")

    fuzz()


def test_any_map_path_and_query_is_answered_or_refused_with_a_4xx(client: TestClient) -> None:
    day = st.sampled_from([DAY, "2026-03-14", "0001-01-01", "9999-12-31"]) | junk
    slot = st.integers(-5, 50).map(str) | number | junk
    kind = st.sampled_from(["current", "predicted"]) | junk

    @FUZZ
    @given(day, slot, kind)
    def fuzz(d: str, s: str, k: str) -> None:
        path = f"/maps/{d.replace('/', '%2F').replace('?', '%3F').replace('#', '%23')}/{s}"
        res = client.get(path.replace("/maps//", "/maps/_/"), params={"kind": k})
        assert res.status_code < 500, (path, k, res.text[:200])

    fuzz()


@pytest.mark.parametrize(
    "args",
    [
        ["--port", "-1"], ["--port", "65536"], ["--port", "x"], ["--threads", "0"],
        ["--threads", "-3"], ["--host", "256.1.1.1"], ["--host", ""], ["--run", "nowhere"],
    ],
)  # fmt: skip
def test_a_bad_serve_option_is_one_line(run: Path, args: list[str]) -> None:
    if args[0] == "--run":
        run = run.parent / args[1]
        args = ["--port", "0"]
    v = serve_option_verdict(run, *args)
    assert v.outcome == "clear", (args, v.why)
