"""The route service (``cabbie serve``): the API against a small trained built-in city.

One run is built per test session (a 10x10 city, an ``ha`` forecast, an untrained Simple-VIN, a
one-epoch MaxEnt IRL, an evaluation) and shared with tests/test_serve_browser.py.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import shutil
import threading
from concurrent.futures import ThreadPoolExecutor
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from cabbie.cli import app as cli_app
from cabbie.evaluation.job import evaluate
from cabbie.evaluation.kinds import recommended
from cabbie.evaluation.scoring import route_times
from cabbie.forecast.job import run_forecast
from cabbie.grid import DIRECTION_NAMES, DIRECTION_STEPS
from cabbie.maxent.train import train_maxent
from cabbie.routing.routers import DRIVER, Queries
from cabbie.serve.app import create_app
from cabbie.serve.errors import field_name
from cabbie.serve.schemas import MAX_BATCH
from cabbie.serve.service import Service, load_service
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.vin.train import train

pytestmark = pytest.mark.slow  # the shared run takes ~20 s to build, once per session

DAY = "2026-03-12"  # a test day of the city below (weekdays from 2026-03-02)


def build_served_run(base: Path) -> Path:
    """Return a small trained, evaluated built-in city under ``base`` (built once per session:
    both serve test modules call this, the second finds it done)."""
    run = base / "serve-run"
    done = run / ".serve-test-ready"
    if not done.exists():
        shutil.rmtree(run, ignore_errors=True)
        simulate_city(CityConfig(days=11, trips_per_day=250, grid_size=(10, 10)), run, report=False)
        run_forecast(run, "ha", folds=2)
        train(run, "simple", preset="demo", epochs=0, score_routes=False)
        train_maxent(run, epochs=1)
        evaluate(run, max_cases=60)
        done.touch()
    return run


@pytest.fixture(scope="session")
def served(tmp_path_factory: pytest.TempPathFactory) -> Service:
    return load_service(build_served_run(tmp_path_factory.getbasetemp()))


@pytest.fixture(scope="session")
def client(served: Service) -> TestClient:
    return TestClient(create_app(served))


def centre(s: Service, row: int, col: int) -> dict[str, float]:
    lon, lat = s.grid.cell_center(row, col)
    return {"lon": float(lon), "lat": float(lat)}


def usable_cells(s: Service) -> list[tuple[int, int]]:
    rows, cols = np.nonzero(s.usable)
    return list(zip(rows.tolist(), cols.tolist(), strict=True))


def far_pair(s: Service) -> tuple[tuple[int, int], tuple[int, int]]:
    cells = usable_cells(s)
    return cells[0], cells[-1]


def body(s: Service, **over: Any) -> dict[str, Any]:
    (r0, c0), (r1, c1) = far_pair(s)
    b: dict[str, Any] = {
        "origin": centre(s, r0, c0),
        "destination": centre(s, r1, c1),
        "depart": f"{DAY}T09:10:00+08:00",
    }
    return b | over


def test_route_is_geojson_through_the_cells_with_moves_and_eta(
    client: TestClient, served: Service
) -> None:
    res = client.post("/route", json=body(served, compare=["dijkstra"]))
    assert res.status_code == 200, res.text
    fc = res.json()
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 2
    main, other = fc["features"]
    assert main["properties"]["method"] == served.default and main["properties"]["role"] == "route"
    assert other["properties"]["method"] == "dijkstra" and other["properties"]["role"] == "compare"
    assert fc["models"] == {served.default: main["properties"]["model"], "dijkstra": "dijkstra"}
    assert fc["day"] == DAY and fc["slot"] == 3  # 09:10 with slots from 08:00, 20 min each
    assert fc["eta_maps"] == "ha forecast"
    (r0, c0), (r1, c1) = far_pair(served)
    for f in fc["features"]:
        p, coords = f["properties"], f["geometry"]["coordinates"]
        assert f["geometry"]["type"] == "LineString" and p["reached"]
        moves = p["moves"]
        assert len(moves) == len(coords) - 1
        assert moves[0]["cell"] == [r0, c0]
        # Each move leaves its cell in its direction, into the next move's cell.
        cells = [tuple(m["cell"]) for m in moves] + [(r1, c1)]
        for m, (a, b) in zip(moves, itertools.pairwise(cells), strict=True):
            step = DIRECTION_STEPS[DIRECTION_NAMES.index(m["direction"])]
            assert (a[0] + step[0], a[1] + step[1]) == b
        # The positions are the cells' centres, in lon/lat.
        lon, lat = served.grid.cell_center(*np.array(cells).T)
        np.testing.assert_allclose(coords, np.stack([lon, lat], axis=1), atol=1e-6)
        # The ETA is the sum of the moves' predicted times; the first move starts in slot 3.
        assert moves[0]["slot"] == 3
        assert p["eta_s"] == pytest.approx(sum(m["seconds"] for m in moves), abs=0.1 * len(moves))
        assert p["arrive"] > p["depart"]


def test_routes_are_the_routers_own_plans_timed_as_the_evaluation_times(
    client: TestClient, served: Service
) -> None:
    (r0, c0), (r1, c1) = far_pair(served)
    o, d = served.grid.node(r0, c0), served.grid.node(r1, c1)
    day = served.day_index[date.fromisoformat(DAY)]
    q = Queries(np.array([o]), np.array([d]), np.array([day]), np.array([3]), np.array([33000.0]))
    for method in served.methods:
        res = client.post("/route", json=body(served, method=method))
        assert res.status_code == 200, res.text
        p = res.json()["features"][0]["properties"]
        path = served.routers[served.methods[method].models[0]].plan(q, served.known)[0]
        cols = served.grid.cols
        assert [m["cell"] for m in p["moves"]] == [list(divmod(int(v), cols)) for v in path[:-1]]
        timed = route_times(
            served.predicted,
            [path],
            q.day,
            q.t0,
            slot_start=28800.0,
            slot_s=1200.0,
            ok=np.array([p["reached"]]),
        )
        if p["reached"]:
            assert p["eta_s"] == pytest.approx(float(timed.seconds[0]), abs=0.05)


def test_fast_methods_plan_on_the_event_loop_and_vins_on_worker_threads(
    client: TestClient, served: Service, monkeypatch: pytest.MonkeyPatch
) -> None:
    import asyncio

    on_loop: list[bool] = []
    plain = Service.route

    def route(self: Service, req: Any) -> dict[str, Any]:
        try:
            asyncio.get_running_loop()
            on_loop.append(True)
        except RuntimeError:  # a worker thread has no event loop
            on_loop.append(False)
        return plain(self, req)

    monkeypatch.setattr(Service, "route", route)
    # What each router declares (``Router.plans``), never a list of classes: the numba searches
    # (MaxEnt IRL's on the costs the service made at load) plan inline; the VINs on a thread.
    assert served.inline == {
        "dijkstra",
        "dijkstra-true-map",
        "dijkstra-true-last",
        "td-oracle",
        "maxent-irl",
    }
    asked = [
        ("dijkstra", []),
        ("dijkstra", ["td-oracle"]),
        ("maxent-irl", []),
        ("simple-vin", []),
        ("dijkstra", ["simple-vin"]),
    ]
    for method, compare in asked:
        res = client.post("/route", json=body(served, method=method, compare=compare))
        assert res.status_code == 200, res.text
    assert on_loop == [True, True, True, False, False]


def test_default_method_is_the_best_fair_method_of_the_report(
    client: TestClient, served: Service
) -> None:
    results = json.loads(served.run.results.read_text())
    served_rows = {m: v for m, v in results["methods"].items() if m in served.methods}
    assert served.default == recommended({"methods": served_rows})  # the report's one rule
    assert not served.methods[served.default].hindsight
    listed = client.get("/methods").json()
    assert listed["default"] == served.default
    names = [m["method"] for m in listed["methods"]]
    assert DRIVER not in names and "driver-true" not in names  # no route for a new trip
    assert {"dijkstra", "maxent-irl", "simple-vin", "td-oracle"} <= set(names)
    flags = {m["method"]: m["hindsight"] for m in listed["methods"]}
    assert flags["td-oracle"] and flags["dijkstra-true-map"] and flags["dijkstra-true-last"]
    assert not flags["dijkstra"] and not flags["maxent-irl"] and not flags["simple-vin"]
    assert [m["default"] for m in listed["methods"]].count(True) == 1


def _bad(s: Service) -> list[tuple[str, Any, int, str]]:
    g = s.grid
    b = body(s)
    # fmt: off
    return [
        ("lon outside bbox", b | {"origin": {"lon": g.max_lon + 0.1, "lat": 39.9}}, 422,
         "origin.lon"),
        ("lat outside bbox", b | {"destination": {"lon": 116.3, "lat": g.min_lat - 1}}, 422,
         "destination.lat"),
        ("lon not a number", b | {"origin": {"lon": "east", "lat": 39.9}}, 422, "origin.lon"),
        ("lon NaN", json.dumps(b | {"origin": {"lon": float("nan"), "lat": 39.9}}), 422,
         "origin.lon"),
        ("lon beyond the earth", b | {"origin": {"lon": 400, "lat": 39.9}}, 422, "origin.lon"),
        ("field misspelt", b | {"origin": {"lng": 116.3, "lat": 39.9}}, 422, "origin.lon"),
        ("unknown field", b | {"speed": 3}, 422, "speed"),
        ("depart past year 9999", b | {"depart": "9999-12-31T23:59:59-12:00"}, 422, "depart"),
        ("depart not a time", b | {"depart": "soon"}, 422, "depart"),
        # a day the run lacks is routed on history (tests/test_live.py), but not by hindsight
        ("hindsight on another day", b | {"depart": "2027-01-05T09:00:00",
                                          "method": "td-oracle"}, 422, "method"),
        ("another day, outside hours", b | {"depart": "2027-01-05T21:00:00"}, 422, "depart"),
        ("before the run's hours", b | {"depart": f"{DAY}T07:59:00+08:00"}, 422, "depart"),
        ("after the run's hours", b | {"depart": f"{DAY}T20:00:00+08:00"}, 422, "depart"),
        ("outside hours in UTC", b | {"depart": f"{DAY}T14:00:00Z"}, 422, "depart"),  # 22:00
        ("unknown method", b | {"method": "teleport"}, 422, "method"),
        ("unknown compare", b | {"compare": ["dijkstra", "teleport"]}, 422, "compare[1]"),
        ("method not a string", b | {"method": 3}, 422, "method"),
        ("same cell", b | {"destination": b["origin"]}, 422, "destination"),
        ("malformed JSON", '{"origin": {"lon": 116.3,', 400, "body"),
        ("not an object", "[1, 2]", 422, "body"),
    ]
    # fmt: on


@pytest.mark.parametrize("case", range(20))
def test_every_bad_route_request_gets_a_4xx_naming_the_field(
    client: TestClient, served: Service, case: int
) -> None:
    cases = _bad(served)
    assert len(cases) == 20
    what, payload, status, field = cases[case]
    if isinstance(payload, str):
        res = client.post("/route", content=payload, headers={"content-type": "application/json"})
    else:
        res = client.post("/route", json=payload)
    assert res.status_code == status, (what, res.text)
    msg = res.json()["message"]
    assert msg.startswith(f"{field}:") or f"; {field}:" in msg, (what, msg)
    assert "Traceback" not in res.text


def test_a_never_driven_cell_is_refused_by_name(client: TestClient, served: Service) -> None:
    blocked = np.argwhere(~served.usable)
    assert len(blocked), "the built-in city has cells no driver goes to (river, palace)"
    r, c = blocked[0]
    res = client.post("/route", json=body(served, destination=centre(served, r, c)))
    assert res.status_code == 422
    assert res.json()["message"].startswith("destination: cell (row")


def test_depart_in_any_zone_is_read_in_the_run_zone(client: TestClient, served: Service) -> None:
    naive = client.post("/route", json=body(served, depart=f"{DAY}T09:10:00")).json()
    utc = client.post("/route", json=body(served, depart=f"{DAY}T01:10:00Z")).json()
    assert naive["depart"] == utc["depart"] == f"{DAY}T09:10:00+08:00"
    assert naive["features"] == utc["features"]


def test_routes_batch_equals_one_router_plan_and_single_routes(
    client: TestClient, served: Service
) -> None:
    cells = usable_cells(served)
    rng = np.random.default_rng(0)
    pick = [rng.choice(len(cells), 2, replace=False) for _ in range(40)]
    pairs: list[dict[str, Any]] = [
        {"origin": centre(served, *cells[a]), "destination": centre(served, *cells[b])}
        for a, b in pick
    ]
    pairs[5]["depart"] = f"{DAY}T15:00:00"  # its own departure
    res = client.post(
        "/routes", json={"pairs": pairs, "depart": f"{DAY}T09:10:00", "method": "dijkstra"}
    )
    assert res.status_code == 200, res.text
    out = res.json()
    assert out["count"] == 40 and out["method"] == "dijkstra" and out["cols"] == 10
    node = [(served.grid.node(*cells[a]), served.grid.node(*cells[b])) for a, b in pick]
    day = served.day_index[date.fromisoformat(DAY)]
    t0 = np.full(40, 33000.0)
    t0[5] = 54000.0
    q = Queries(
        np.array([o for o, _ in node]),
        np.array([d for _, d in node]),
        np.full(40, day),
        np.array([served.maps.slot_of(t) for t in t0]),
        t0,
    )
    plans = served.routers["dijkstra"].plan(q, served.known)
    assert [r["cells"] for r in out["routes"]] == [p.tolist() for p in plans]
    for i in (0, 5, 17):
        one = client.post(
            "/route",
            json={**pairs[i], "depart": pairs[i].get("depart", f"{DAY}T09:10:00"),
                  "method": "dijkstra"},
        ).json()["features"][0]["properties"]  # fmt: skip
        assert one["eta_s"] == out["routes"][i]["eta_s"]
        assert len(one["moves"]) == len(out["routes"][i]["cells"]) - 1
    with_geo = client.post(
        "/routes", json={"pairs": pairs[:2], "depart": f"{DAY}T09:10:00", "geometry": True}
    ).json()
    assert len(with_geo["routes"][0]["coordinates"]) == len(with_geo["routes"][0]["cells"])


def test_routes_batch_limit_and_bad_pairs_are_named(client: TestClient, served: Service) -> None:
    (r0, c0), (r1, c1) = far_pair(served)
    pair = {"origin": centre(served, r0, c0), "destination": centre(served, r1, c1)}
    full = client.post("/routes", json={"pairs": [pair] * MAX_BATCH, "depart": f"{DAY}T09:10"})
    assert full.status_code == 200 and full.json()["count"] == MAX_BATCH
    res = client.post("/routes", json={"pairs": [pair] * (MAX_BATCH + 1), "depart": f"{DAY}T09:10"})
    assert res.status_code == 422 and res.json()["message"].startswith("pairs:")
    assert "10000" in res.json()["message"]
    res = client.post("/routes", json={"pairs": [], "depart": f"{DAY}T09:10"})
    assert res.status_code == 422 and res.json()["message"].startswith("pairs:")
    bad = [pair, pair, {**pair, "origin": {"lon": 0.0, "lat": 0.0}}]
    res = client.post("/routes", json={"pairs": bad, "depart": f"{DAY}T09:10"})
    assert res.status_code == 422 and res.json()["message"].startswith("pairs[2].origin.lon:")
    res = client.post("/routes", json={"pairs": [pair]})  # no depart at all: now (issue 27)
    assert res.status_code == 200 or res.json()["message"].startswith("depart:"), res.text
    res = client.post("/routes", json={"pairs": [pair, {**pair, "depart": f"{DAY}T09:10"}]})
    assert res.status_code == 422 and res.json()["message"].startswith("pairs[0].depart:")
    late = [pair, {**pair, "depart": f"{DAY}T23:00"}]
    res = client.post("/routes", json={"pairs": late, "depart": f"{DAY}T09:10"})
    assert res.status_code == 422 and res.json()["message"].startswith("pairs[1].depart:")
    res = client.post("/routes", json={"pairs": [pair], "depart": f"{DAY}T09:10", "method": "x"})
    assert res.status_code == 422 and res.json()["message"].startswith("method:")


def test_maps_are_the_current_and_predicted_maps_per_cell(
    client: TestClient, served: Service
) -> None:
    day = served.day_index[date.fromisoformat(DAY)]
    for kind, maps in (("current", served.known.current), ("predicted", served.predicted)):
        res = client.get(f"/maps/{DAY}/4", params={"kind": kind})
        assert res.status_code == 200, res.text
        fc = res.json()
        assert fc["kind"] == kind and fc["start"] == "09:20" and len(fc["features"]) == 100
        f = fc["features"][23]
        r, c = f["properties"]["row"], f["properties"]["col"]
        assert (r, c) == (2, 3)
        want = maps[day, 4, :, r, c]
        got = np.array([np.inf if v is None else v for v in f["properties"]["seconds"]])
        np.testing.assert_allclose(got, want, atol=0.05)
        ring = f["geometry"]["coordinates"][0]
        lon, lat = served.grid.cell_center(r, c)
        assert np.mean([p[0] for p in ring[:4]]) == pytest.approx(lon)
        assert np.mean([p[1] for p in ring[:4]]) == pytest.approx(lat)
    assert not np.allclose(served.known.current, served.predicted)  # two different maps
    assert client.get("/maps/2026-03-14/4").status_code == 404
    res = client.get(f"/maps/{DAY}/36")
    assert res.status_code == 404 and res.json()["message"].startswith("slot:")
    res = client.get(f"/maps/{DAY}/4", params={"kind": "future"})
    assert res.status_code == 422 and res.json()["message"].startswith("kind:")
    res = client.get("/maps/yesterday/4")
    assert res.status_code == 422 and res.json()["message"].startswith("day:")


def test_health_info_docs_and_the_offline_page(client: TestClient, served: Service) -> None:
    h = client.get("/health").json()
    assert h["status"] == "ok" and h["models"] == len(served.routers)
    info = client.get("/info").json()
    assert info["days"][0] == "2026-03-02" and info["slots"][:2] == ["08:00", "08:20"]
    assert DAY in info["test_days"] and info["roads"] is not None
    assert np.array(info["usable"]).shape == (10, 10)
    spec = client.get("/openapi.json").json()
    assert {"/route", "/routes", "/methods", "/maps/{day}/{slot}", "/health"} <= set(spec["paths"])
    assert client.get("/docs").status_code == 200
    page = client.get("/")
    assert page.status_code == 200 and "/static/app.js" in page.text
    static = Path(__file__).resolve().parents[1] / "src" / "cabbie" / "serve" / "static"
    for f in static.iterdir():
        assert client.get(f"/static/{f.name}").status_code == 200
        text = f.read_text().replace("http://www.w3.org/2000/svg", "")
        assert "http://" not in text and "https://" not in text, f"{f.name} reaches out"


def test_parallel_requests_plan_what_sequential_ones_do(
    client: TestClient, served: Service
) -> None:
    cells = usable_cells(served)
    rng = np.random.default_rng(1)
    reqs = []
    for i in range(24):
        a, b = rng.choice(len(cells), 2, replace=False)
        method = list(served.methods)[i % len(served.methods)]
        reqs.append(
            body(
                served,
                origin=centre(served, *cells[a]),
                destination=centre(served, *cells[b]),
                method=method,
            )
        )
    seq = [client.post("/route", json=r).json() for r in reqs]
    barrier = threading.Barrier(8)

    def ask(r: dict[str, Any]) -> Any:
        with contextlib.suppress(threading.BrokenBarrierError):
            barrier.wait(timeout=0.5)
        return client.post("/route", json=r).json()

    with ThreadPoolExecutor(8) as pool:
        par = list(pool.map(ask, reqs))
    assert par == seq


def test_field_names_read_like_the_request() -> None:
    assert field_name(("body", "pairs", 3, "origin", "lon")) == "pairs[3].origin.lon"
    assert field_name(("body",)) == "body"
    assert field_name(("query", "kind")) == "kind"


def test_cli_serve_refuses_a_run_without_models(served: Service, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(served.run.root, run, ignore=shutil.ignore_patterns("vin", "maxent"))
    res = CliRunner().invoke(cli_app, ["serve", "--run", str(run), "--port", "0"])
    assert res.exit_code == 2 and "cabbie train" in res.output
