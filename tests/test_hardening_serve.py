"""Issue 29, the service: bounded work, limits, the documented error shape, damaged artifacts.

Each HTTP and artifact case is one of ``fuzz/cases29.py`` (the survey's), here required to be
refused clearly (a 4xx naming the fault, or one line) or answered.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from cabbie import graph
from cabbie.routing.routers import Queries
from cabbie.serve import service as service_module
from cabbie.serve.app import create_app
from cabbie.serve.limits import Admission, RequestError
from cabbie.serve.service import Service, load_service, plan_chunked
from fuzz.cases29 import (
    SERVE_ARTIFACTS,
    http_cases,
    http_verdict,
    load_verdict,
    serve_option_verdict,
)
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


@pytest.mark.parametrize("case", range(14))
def test_each_hand_made_request_is_answered_or_refused_by_a_short_4xx(
    client: TestClient, served: Service, case: int
) -> None:
    cases = http_cases(served)
    assert len(cases) == 14
    name, path, body, headers, want = cases[case]
    res = client.post(path, content=body, headers=headers)
    v = http_verdict(res, want)
    assert v.outcome in {"ok", "clear"}, (name, v.why)
    assert res.status_code in want, (name, v.why)


def test_a_departure_near_the_datetime_limits_names_the_field(
    client: TestClient, served: Service
) -> None:
    _, path, body, headers, _ = http_cases(served)[2]
    res = client.post(path, content=body, headers=headers)
    assert res.json()["message"].startswith("pairs[0].depart:"), res.text


def test_an_error_never_echoes_a_huge_input(client: TestClient, served: Service) -> None:
    b = json.loads(http_cases(served)[12][2])
    res = client.post("/route", json=b | {"method": "m" * 5000})
    assert res.status_code == 422 and len(res.content) < 2000, res.text[:300]
    res = client.post("/route", json=b | {"q" * 200_000: 1})
    assert res.status_code == 422 and len(res.content) < 2000
    assert "200,000 characters" in res.json()["message"]
    res = client.post("/route", json=b | {"method": "nope" * 30})
    assert res.status_code == 422 and len(res.content) < 2000


def test_a_full_queue_gets_503_with_retry_after(client: TestClient, served: Service) -> None:
    admission: Admission = client.app.state.admission  # type: ignore[attr-defined]
    body = json.loads(http_cases(served)[13][2])
    full = admission.active, admission.queued_cap
    admission.active, admission.queued_cap = admission.active_cap, 0  # busy, no room to wait
    try:
        res = client.post("/routes", json=body)
    finally:
        admission.active, admission.queued_cap = full
    assert res.status_code == 503 and res.headers["retry-after"].isdigit()
    assert res.json()["message"].startswith("busy:")
    assert client.post("/routes", json=body).status_code == 200  # room again


def test_admission_holds_batches_to_the_pairs_in_flight_in_arrival_order() -> None:
    async def scenario() -> list[str]:
        adm = Admission(active=10, queued=10, wait_s=5.0)
        log: list[str] = []

        async def batch(name: str, n: int, hold: float) -> None:
            try:
                async with adm.admit(n):
                    log.append(f"start {name} ({adm.active})")
                    await asyncio.sleep(hold)
            except RequestError as exc:
                log.append(f"{name} {exc.status}")

        tasks = [asyncio.create_task(batch("a", 8, 0.05))]
        await asyncio.sleep(0)
        tasks += [asyncio.create_task(batch("b", 6, 0.01))]  # waits: 8 + 6 > 10
        await asyncio.sleep(0)
        tasks += [asyncio.create_task(batch("c", 4, 0.01))]  # waits too (b is ahead), then both
        await asyncio.sleep(0)
        tasks += [asyncio.create_task(batch("d", 9, 0.01))]  # the queue holds 10: refused
        await asyncio.gather(*tasks)
        assert adm.active == 0 and not adm.waiting
        return log

    assert asyncio.run(scenario()) == ["start a (8)", "d 503", "start b (10)", "start c (10)"]


def test_a_batch_waiting_too_long_gets_503() -> None:
    async def scenario() -> int:
        adm = Admission(active=1, queued=5, wait_s=0.05)
        async with adm.admit(1):
            with pytest.raises(RequestError) as exc:
                async with adm.admit(1):
                    pass
        assert adm.active == 0 and not adm.waiting
        return exc.value.status

    assert asyncio.run(scenario()) == 503


def test_chunked_planning_plans_what_one_call_does(served: Service) -> None:
    cells = np.flatnonzero(served.usable.ravel())
    rng = np.random.default_rng(3)
    n = 25
    o, d = rng.choice(cells, n), rng.choice(cells, n)
    q = Queries(o, d, np.full(n, 9), np.full(n, 3), np.full(n, 33000.0))
    for router in served.routers.values():
        whole = [p.tolist() for p in router.plan(q, served.known)]
        chunked = plan_chunked(router, q, served.known, chunk=7)
        assert [p.tolist() for p in chunked] == whole, router.name


def test_the_compiled_planners_release_the_gil() -> None:
    # A batch in a worker thread must not stall the event loop (bench/serve.py measures it).
    for kernel in ("_td_dijkstra", "_backtrack", "_time_moves"):
        assert getattr(graph, kernel).targetoptions.get("nogil") is True, kernel


def test_openapi_documents_the_bodies_the_handlers_read(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for path, model in (("/route", "RouteRequest"), ("/routes", "RoutesRequest")):
        body = spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]
        assert body["schema"] == {"$ref": f"#/components/schemas/{model}"}
        assert "properties" in spec["components"]["schemas"][model]
    assert "503" in spec["paths"]["/routes"]["post"]["responses"]


@pytest.mark.parametrize("case", range(len(SERVE_ARTIFACTS)))
def test_a_damaged_artifact_is_refused_in_one_line_naming_it(
    run: Path, tmp_path: Path, case: int
) -> None:
    name, rel, damage, named = SERVE_ARTIFACTS[case]
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    damage(copy / rel)
    v = load_verdict(copy, named)
    assert v.outcome == "clear", (name, v.why)


def test_a_missing_run_directory_is_named_as_such(tmp_path: Path) -> None:
    v = load_verdict(tmp_path / "nope", "no such run directory")
    assert v.outcome == "clear", v.why


def test_a_port_in_use_is_refused_before_loading(
    run: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_loading(*a: object, **k: object) -> None:
        raise AssertionError("the models were loaded")

    monkeypatch.setattr(service_module, "load_service", no_loading)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = str(s.getsockname()[1])
        v = serve_option_verdict(run, "--port", port)
    assert v.outcome == "clear" and f"--port {port}" in v.why, v.why


def test_a_large_batch_is_validated_in_chunks_with_its_places_kept(
    client: TestClient, served: Service
) -> None:
    from cabbie.serve.limits import INLINE_PARSE_BYTES, VALIDATE_CHUNK
    from cabbie.serve.schemas import RoutesRequest

    b = json.loads(http_cases(served)[12][2])
    pair = {"origin": b["origin"], "destination": b["destination"]}
    pairs = [pair] * 3000
    body = {"pairs": pairs, "depart": b["depart"], "method": "dijkstra"}
    assert len(json.dumps(body)) > INLINE_PARSE_BYTES and len(pairs) > 4 * VALIDATE_CHUNK
    res = client.post("/routes", json=body)
    assert res.status_code == 200 and res.json()["count"] == 3000
    bad = [*pairs[:1234], {**pair, "origin": {"lon": "east", "lat": 1.0}}, *pairs[1235:]]
    res = client.post("/routes", json=body | {"pairs": bad})
    assert res.status_code == 422 and res.json()["message"].startswith("pairs[1234].origin.lon:")
    from cabbie.serve import limits

    whole = RoutesRequest.model_validate_json(json.dumps(body))
    assert limits._validate_in_chunks(RoutesRequest, json.dumps(body).encode(), "pairs") == whole


def test_a_batch_answer_over_http_is_service_routes_encoded(
    client: TestClient, served: Service
) -> None:
    # The answer is encoded in chunks (limits.encode_json): byte for byte JSONResponse's.
    from starlette.responses import JSONResponse

    from cabbie.serve.schemas import RoutesRequest

    b = json.loads(http_cases(served)[12][2])
    cells = np.flatnonzero(served.usable.ravel())
    rng = np.random.default_rng(5)
    pairs = []
    for o, d in zip(rng.choice(cells, 700), rng.choice(cells, 700), strict=True):
        if o != d:
            (lon0, lat0), (lon1, lat1) = (served.grid.cell_center(*served.grid.cell(int(v)))
                                          for v in (o, d))  # fmt: skip
            pairs.append({"origin": {"lon": float(lon0), "lat": float(lat0)},
                          "destination": {"lon": float(lon1), "lat": float(lat1)}})  # fmt: skip
    for method in ("dijkstra", "td-oracle"):
        body = {"pairs": pairs, "depart": b["depart"], "method": method, "geometry": True}
        res = client.post("/routes", json=body)
        assert res.status_code == 200 and res.headers["content-type"] == "application/json"
        want = JSONResponse(served.routes(RoutesRequest.model_validate(body))).body
        assert res.content == want
