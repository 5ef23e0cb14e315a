"""Live edge maps on a road run (issue 27 on roads): the grid's live state's trips matched by
``cabbie match``'s matcher as they complete, routes for now on the road network.

On the small SUMO city of tests/roadcity.py (10 days, matched onto its own roads, an edge
``ha`` forecast); each test that writes RUN/live works on a copy. The two that start
``cabbie serve`` in a process of its own are marked slow.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import warnings
from datetime import date, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from cabbie.cli import app as cli_app
from cabbie.graph import time_routes
from cabbie.known import road_network
from cabbie.live.fixes import FixBatch, from_arrow_ipc
from cabbie.live.knowledge import FADE_S, LiveView, day_known, live_current, with_forecast
from cabbie.live.replay import day_fixes, http_post, recorded_fixes, replay, take
from cabbie.live.roads import LiveRoads, road_history
from cabbie.live.state import WINDOW_S
from cabbie.maps import TrafficMaps
from cabbie.roads.edgemaps import EdgeMaps, build_etm
from cabbie.routing.routers import Queries
from cabbie.run import Run, read_parquet
from cabbie.serve.roads import LiveRoadService, RoadService, create_road_app, load_road_service
from roadcity import matched_city

ROOT = Path(__file__).resolve().parents[1]
DAY = 7  # the replayed day (a test day of the run's split)


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("libsumo")
    run = matched_city(tmp_path_factory.mktemp("liveroads") / "run", days=10, fares_per_day=200)
    r = CliRunner().invoke(
        cli_app, ["forecast", "--run", str(run), "--network", "roads", "--model", "ha"]
    )
    assert r.exit_code == 0, r.output
    return run


def _copy(city: Path, tmp: Path) -> Path:
    run = tmp / "run"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("live"))
    return run


def _poster(client: TestClient) -> Any:
    def post(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        r = client.post("/fixes", content=body, headers=headers)
        return r.status_code, r.json()

    return post


def _day(road: RoadService, until: str | None = None) -> tuple[date, FixBatch]:
    """Return the replayed day and its recorded fixes (up to local ``until``, HH:MM)."""
    day = road.known.day[DAY].astype(object)
    fixes = day_fixes(recorded_fixes(road.run)[0], day, road.known.tz)
    if until is not None:
        end = datetime.fromisoformat(f"{day}T{until}").replace(tzinfo=road.tz).timestamp()
        fixes = take(fixes, np.flatnonzero(fixes.t < end))
    return day, fixes


def _served(run: Path, **kw: Any) -> tuple[RoadService, LiveRoadService, TestClient]:
    road = load_road_service(run)
    live = LiveRoadService(road, **kw)
    return road, live, TestClient(create_road_app(road, live))


def _batch_traversals(run: Run) -> dict[str, np.ndarray]:
    trav = read_parquet(run.traversals)
    return {
        "trip_id": trav["trip_id"].to_numpy(),
        "edge": trav["edge"].to_numpy().astype(np.int64),
        "t_enter": trav["t_enter"].cast(pa.int64()).to_numpy() / 1000.0,
        "t_exit": trav["t_exit"].cast(pa.int64()).to_numpy() / 1000.0,
        "share": trav["share"].to_numpy(),
    }


def _mid(road: RoadService, e: int) -> dict[str, float]:
    net = road.net
    i = net.offset[e] + (net.offset[e + 1] - net.offset[e]) // 2
    return {"lon": float(net.shape_lon[i]), "lat": float(net.shape_lat[i])}


# --- the state -------------------------------------------------------------------------------


def test_a_replayed_day_gives_cabbie_matchs_edge_maps_of_that_day(
    city: Path, tmp_path: Path
) -> None:
    """``cabbie replay``'s client posts the recorded day in batches of 60 s through HTTP; the
    live edge maps equal etm.npz's day, before the day is settled (the last trips stand in
    provisionally, matched on all their fixes) and after, and the trips are the batch's."""
    road, live, client = _served(_copy(city, tmp_path))
    day, fixes = _day(road)
    replay(fixes, _poster(client), day=day, speed=0)
    etm = EdgeMaps.load(road.run.etm)
    mean, count = live.state.day_maps(np.datetime64(day))
    assert count.sum() > 100 and live.state.summary()["roads"]["open_trips"] > 0
    np.testing.assert_array_equal(count, etm.count[DAY])
    np.testing.assert_allclose(mean, etm.etm[DAY], rtol=1e-6)  # NaN where both have none
    # The last 5 minutes: cabbie match's traversals that left their edge then.
    want = _recent_of_batch(road.run, live.state.watermark, road.net.n_edges)
    got = live.state.recent_map()
    assert want[1].sum() > 10
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[0], want[0], rtol=1e-9)
    report = client.get("/live").json()
    assert report["network"] == "roads" and report["coverage"]["day"] == str(day)
    assert report["received"] == report["kept"] + report["rejected"] + report["pending"]
    live.state.flush()
    mean, count = live.state.day_maps(np.datetime64(day))
    np.testing.assert_array_equal(count, etm.count[DAY])
    np.testing.assert_allclose(mean, etm.etm[DAY], rtol=1e-6)
    s = live.state.summary()
    trips = read_parquet(road.run.trips, ["trip_id", "day"])
    of_day = pc.equal(trips["day"], pa.scalar(day, pa.date32())).to_numpy(zero_copy_only=False)
    assert s["trips"] == int(of_day.sum()) == sum(s["roads"]["trips_by_status"].values())
    tr = _batch_traversals(road.run)
    day_ids = set(trips["trip_id"].to_numpy()[of_day].tolist())
    assert s["roads"]["traversals"] == int(np.isin(tr["trip_id"], list(day_ids)).sum())
    assert s["roads"]["open_trips"] == 0 and s["pending"] == 0


def test_an_open_trip_is_in_the_edge_maps_at_once_and_replaced_not_added(city: Path) -> None:
    """One taxi's day, two fixes a batch: while a trip is open its edges are those of its fixes
    so far matched (so a fix is in the maps in its own batch, and a trip matched again
    replaces what it gave before); once over, the trip's traversals are the batch's."""
    run = Run(city)
    net, axes = road_network(run), TrafficMaps.load(run.ttm)
    etm = EdgeMaps.load(run.etm)
    day = axes.day[DAY].astype(object)
    fixes = day_fixes(recorded_fixes(run)[0], day, axes.tz)
    # The taxi whose first trip of the day has the most fixes.
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day", "start", "n_fixes"])
    trips = trips.filter(pc.equal(trips["day"], pa.scalar(day, pa.date32()))).sort_by("start")
    vehicles = trips["vehicle_id"].to_numpy(zero_copy_only=False)
    _, first = np.unique(vehicles, return_index=True)
    best = vehicles[first[np.argmax(trips["n_fixes"].to_numpy()[first])]]
    taxi = take(fixes, np.flatnonzero(fixes.vehicle == best))
    lr = LiveRoads.for_run(run, net, axes.grid)
    d64 = np.datetime64(day)
    provisional_steps = 0
    for i in range(0, len(taxi), 2):
        part = take(taxi, np.arange(i, min(i + 2, len(taxi))))
        lr.apply(part, float(part.t[-1]) + 1)
        if lr.tally["matched"] == 0 and lr.prov:
            ((_, open_trips),) = lr.prov.items()
            ((tt, lon, lat),) = open_trips
            x, y = lr.matcher.project(lon, lat)
            _, _, tr = lr.matcher.match(x, y, tt)  # the open trip's fixes so far, matched
            want = build_etm(tr.edge, np.round(tr.t_enter * 1e3) / 1e3,
                             np.round(tr.t_exit * 1e3) / 1e3, tr.share, net.edge_id,
                             axes)  # fmt: skip
            got = lr.day_maps(d64)[1]
            np.testing.assert_array_equal(got, want.count[DAY])
            provisional_steps += int(got.sum() > 0)
    assert provisional_steps >= 3  # in the maps before the trip was over
    lr.flush()
    assert lr.tally["matched"] >= 1
    # The batch's traversals of this taxi's trips that day.
    tr_all = _batch_traversals(run)
    sel = np.isin(tr_all["trip_id"], trips["trip_id"].to_numpy()[vehicles == best])
    want = build_etm(tr_all["edge"][sel], tr_all["t_enter"][sel], tr_all["t_exit"][sel],
                     tr_all["share"][sel], net.edge_id, axes)  # fmt: skip
    mean, count = lr.day_maps(d64)
    assert count.sum() > 0 and count.sum() < etm.count[DAY].sum()
    np.testing.assert_array_equal(count, want.count[DAY])
    np.testing.assert_allclose(mean, want.etm[DAY], rtol=1e-6)


def test_a_state_read_back_from_its_snapshot_goes_on_as_if_never_stopped(city: Path) -> None:
    run = Run(city)
    net, axes = road_network(run), TrafficMaps.load(run.ttm)
    day = axes.day[DAY].astype(object)
    fixes = day_fixes(recorded_fixes(run)[0], day, axes.tz)
    whole, parted = LiveRoads.for_run(run, net, axes.grid), LiveRoads.for_run(run, net, axes.grid)
    cuts = np.linspace(0, len(fixes), 30).astype(int)
    for k, (a, b) in enumerate(itertools.pairwise(cuts)):
        part = take(fixes, np.arange(a, b))
        if k == 14:  # mid-day: open trips, their final fixes, provisional traversals
            assert parted.open and parted.prov and len(parted.provisional())
            arrays = {k: np.array(v) for k, v in parted.to_arrays().items()}
            parted = LiveRoads.for_run(run, net, axes.grid, arrays)
            assert len(parted.provisional()) == len(whole.provisional())
        for st in (whole, parted):
            st.apply(part, float(part.t[-1]) + 1)
    for st in (whole, parted):
        st.flush()
    assert parted.summary() == whole.summary()
    a, b = whole.day_maps(np.datetime64(day)), parted.day_maps(np.datetime64(day))
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[0], b[0])


def test_live_edge_values_blend_into_history_by_the_stated_rule(city: Path) -> None:
    """The grid's rule on edges: up to now a slot's own live value, else the previous slot's,
    else history; in the slot of now the last 5 minutes first; ahead, w * live + (1 - w) *
    history with w = 1 - dt / FADE_S; edges the fleet did not drive are history."""
    n_slots, n_edges = 8, 4
    hist = np.full((n_slots, n_edges), 100.0)
    slot_maps = np.full((n_slots, n_edges), np.nan)
    slot_maps[1, 0] = 40.0  # driven in slot 1 only
    slot_maps[2, 1] = 70.0  # driven in slot 2 (now)
    recent = np.full(n_edges, np.nan)
    recent[2] = 55.0
    start = np.arange(n_slots) * 1200.0
    now_s = 2 * 1200 + 600.0
    view = LiveView(now_s, slot_maps, np.isfinite(slot_maps), recent, np.isfinite(recent))
    out, now_slot = live_current(view, hist, start, 1200.0)
    assert now_slot == 2 and out[1, 0] == 40 and out[2, 0] == 40
    assert out[2, 1] == 70 and out[2, 2] == 55 and out[2, 3] == 100 and out[0, 0] == 100
    w = 1 - (start[3] - now_s) / FADE_S
    assert out[3, 1] == pytest.approx(w * 70 + (1 - w) * 100) and out[3, 3] == 100
    assert (out[7] == 100).all()  # more than an hour ahead: history alone
    pred = np.full((n_slots, n_edges), 30.0)
    pred[4, 0] = np.nan
    ahead = with_forecast(out, pred, now_slot)
    assert (ahead[3] == 30).all() and ahead[4, 0] == out[4, 0] and (ahead[:3] == out[:3]).all()
    # History: the run's days of that weekday, filled as the road routers fill the run's maps.
    run = Run(city)
    etm, net = EdgeMaps.load(run.etm), road_network(run)
    fit = np.array(run.split(len(etm.day)).fit)
    wd = int(etm.day[DAY].astype(object).weekday())
    h, n_days = road_history(etm, fit, net.free_time, wd)
    same = [i for i, d in enumerate(etm.day) if d.astype(object).weekday() == wd]
    assert n_days == len(same) >= 1 and np.isfinite(h).all() and h.shape == etm.etm.shape[1:]
    seen = np.isfinite(etm.etm[same]).any(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # edges never seen on those days
        mean = np.nanmean(etm.etm[same], axis=0)
    np.testing.assert_allclose(h[seen], mean[seen], rtol=1e-6)


# --- routes for now ------------------------------------------------------------------------


def _offline_route(
    road: RoadService,
    live: LiveRoadService,
    day: date,
    at: datetime,
    depart: datetime,
    maps: tuple[np.ndarray, np.ndarray],
    recent: tuple[np.ndarray, np.ndarray],
    method: str,
    ends: tuple[int, int],
) -> tuple[list[int], float]:
    """Return (edges, duration) of ``method``'s route planned offline on a one-day road Known
    made from ``maps`` and ``recent`` by the stated rule at ``at``."""
    k = road.known
    now_s = at.hour * 3600 + at.minute * 60 + at.second + at.microsecond / 1e6
    hist = live.history(day.weekday())[0]
    view = LiveView(now_s, maps[0], maps[1], recent[0], recent[1])
    current, slot = live_current(view, hist, k.slot_start, k.slot_s)
    preds = live.forecasts(day, slot, maps[0])
    known = day_known(
        k, np.datetime64(day), current, {"ha": with_forecast(current, preds["ha"], slot)}
    )
    t0 = depart.hour * 3600 + depart.minute * 60 + depart.second
    dslot = int((t0 - k.first_slot_s) // k.slot_s)
    q = Queries(np.array([ends[0]]), np.array([ends[1]]), np.array([0]), np.array([dslot]),
                np.array([float(t0)]))  # fmt: skip
    path = road.routers[method].plan(q, known)[0]
    pred = known.filled(known.predicted("ha"))
    t = time_routes(known.graph, pred, [path], q.day, q.t0, slot_start=k.first_slot_s,
                    slot_s=k.slot_s)  # fmt: skip
    return [int(e) for e in path[1:]], float(t.eta[0])


def _recent_of_batch(run: Run, now_t: float, n_edges: int) -> tuple[np.ndarray, np.ndarray]:
    tr = _batch_traversals(run)
    ok = (tr["share"] >= 0.5) & (tr["t_exit"] >= tr["t_enter"])
    ok &= (tr["t_exit"] >= now_t - WINDOW_S) & (tr["t_exit"] <= now_t)
    sec = (tr["t_exit"][ok] - tr["t_enter"][ok]) / tr["share"][ok]
    s = np.bincount(tr["edge"][ok], weights=sec, minlength=n_edges)
    c = np.bincount(tr["edge"][ok], minlength=n_edges)
    with np.errstate(invalid="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan), c


def test_a_route_at_t_is_the_offline_road_routers_route_on_the_batch_maps(
    city: Path, tmp_path: Path
) -> None:
    """After the replayed day, a route departing at t on that (live) day is, edge for edge and
    to the tenth of a second, Dijkstra's and the ha-forecast Dijkstra's planned offline on a
    Known made by the stated rule from cabbie match's maps of that day (and its traversals of
    the 5 minutes before t)."""
    road, live, client = _served(_copy(city, tmp_path))
    day, fixes = _day(road)
    replay(fixes, _poster(client), day=day, speed=0)
    o, d = 3, 40
    # In slot 1, the route running into slot 2: ahead, where the forecast made at slot 1 counts.
    depart = datetime.fromisoformat(f"{day}T08:38:30").replace(tzinfo=road.tz)
    body = {"origin": _mid(road, o), "destination": _mid(road, d), "depart": depart.isoformat(),
            "method": "dijkstra", "compare": ["dijkstra-ha"]}  # fmt: skip
    r = client.post("/route", json=body)
    assert r.status_code == 200, r.text
    answer = r.json()
    info = answer["information"]
    assert info["day"] == "live" and info["clock"] == "given" and info["timed_on"] == "ha"
    assert info["forecast"] == {"models": ["ha"], "made_at_slot": 1}
    assert info["live"]["traversals_this_slot"] > 0
    at = datetime.fromisoformat(info["maps_at"])
    assert at == depart
    # The "last 5 minutes" map is the stream's: t is 21 minutes behind the newest fix, so it
    # reads none (the slot maps are the day's whole).
    assert info["live"]["traversals_last_5_min"] == 0
    etm = EdgeMaps.load(road.run.etm)
    none = (np.full(road.net.n_edges, np.nan), np.zeros(road.net.n_edges, np.int64))
    ids = list(road.net.edge_id)
    for route in answer["routes"]:
        batch = (etm.etm[DAY], etm.count[DAY])
        edges, duration = _offline_route(road, live, day, at, depart, batch, none,
                                         route["model"], (o, d))  # fmt: skip
        assert [ids.index(s["edge"]) for s in route["legs"][0]["steps"]] == edges
        assert route["duration"] == pytest.approx(duration, abs=0.051)
        assert route["reached"]
    bad = client.post("/route", json={**body, "method": "td-oracle"})
    assert bad.status_code == 422 and "recorded truth" in bad.json()["message"]


def test_a_route_for_now_is_planned_on_the_live_maps_at_the_fleets_clock(
    city: Path, tmp_path: Path
) -> None:
    """Half-way through the replayed day a route for now (no ``depart``) says it used the live
    maps at the fleet's clock and the forecast made at the slot boundary, and is the offline
    routers' route on the live state's own maps read at that time; any other date is history,
    a recorded day the run's own maps."""
    road, live, client = _served(_copy(city, tmp_path))
    day, fixes = _day(road, until="08:38")
    replay(fixes, _poster(client), day=day, speed=0)
    o, d = 3, 40
    body = {"origin": _mid(road, o), "destination": _mid(road, d), "compare": ["dijkstra-ha"]}
    r = client.post("/route", json=body)
    assert r.status_code == 200, r.text
    answer = r.json()
    info = answer["information"]
    assert info["day"] == "live" and info["clock"] == "fleet (newest fix)"
    assert info["forecast"] == {"models": ["ha"], "made_at_slot": 1} and info["slot"] == 1
    at, depart = datetime.fromisoformat(info["maps_at"]), datetime.fromisoformat(answer["depart"])
    assert at.timestamp() == pytest.approx(live.state.watermark, abs=1.5)
    maps = live.state.day_maps(np.datetime64(day))
    recent = live.state.recent_map(min(at.timestamp(), live.state.watermark))
    ids = list(road.net.edge_id)
    for route in answer["routes"]:
        edges, duration = _offline_route(road, live, day, at, depart, maps, recent,
                                         route["model"], (o, d))  # fmt: skip
        assert [ids.index(s["edge"]) for s in route["legs"][0]["steps"]] == edges
        assert route["duration"] == pytest.approx(duration, abs=0.051)
    other = client.post("/route", json={**body, "depart": "2027-01-05T08:30:00"}).json()
    assert other["information"]["day"] == "history"
    assert other["information"]["history"]["weekday"] == "Tuesday"
    recorded = f"{road.known.day[3]}T08:30:00"
    mine = client.post("/route", json={**body, "depart": recorded}).json()
    assert mine["information"]["day"] == "recorded"
    assert mine["routes"] == road.route(road_request(body, recorded))["routes"]


def road_request(body: dict[str, Any], depart: str) -> Any:
    from cabbie.serve.schemas import RouteRequest

    return RouteRequest.model_validate({**body, "depart": depart})


# --- durable state and the command ---------------------------------------------------------


def test_a_restarted_service_resumes_from_its_snapshot_and_journal(
    city: Path, tmp_path: Path
) -> None:
    """A snapshot every 5 batches (RUN/live/roads/snapshot.npz, then the journal's tail): a
    restart mid-day stands where the service stood, a retried batch is applied once, and the
    rest of the day ends where an uninterrupted state ends."""
    run = _copy(city, tmp_path)
    road, live, client = _served(run, snapshot_every=5)
    day, fixes = _day(road)
    # The first 33 of replay's batches of 60 s of the day (its batch ids are the day's and
    # the batch's number).
    half = take(fixes, np.flatnonzero(fixes.t < fixes.t[0] + 33 * 60.0))
    replay(half, _poster(client), day=day, speed=0)
    root = run / "live" / "roads"
    tail = list((root / "journal").glob("*.arrow"))
    assert (root / "snapshot.npz").exists() and 0 < len(tail) < 5
    with np.load(root / "snapshot.npz") as z:
        assert len(z["roads_prov_vid"]) and len(z["roads_open_vid"])  # open trips held
    before = live.state.summary()
    _, live2, client2 = _served(run, snapshot_every=5)
    assert live2.resumed["snapshot_batches"] > 0 and live2.resumed["journal_batches"] > 0
    assert live2.state.summary() == before
    a, b = live.state.day_maps(np.datetime64(day)), live2.state.day_maps(np.datetime64(day))
    np.testing.assert_array_equal(a[1], b[1])
    replay(half, _poster(client2), day=day, speed=0)  # every batch id known: applied once
    assert live2.state.summary() == before
    replay(fixes, _poster(client2), day=day, speed=0)  # the whole day: the rest applied
    reference = LiveRoads.for_run(Run(run), road.net, road.known.grid)

    def apply(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        reference.apply(from_arrow_ipc(body), time.time())
        return 200, {}

    replay(fixes, apply, day=day, speed=0)
    for st in (reference, live2.state):
        st.flush()
    assert live2.state.summary() == reference.summary()
    etm = EdgeMaps.load(Run(run).etm)
    mean, count = live2.state.day_maps(np.datetime64(day))
    np.testing.assert_array_equal(count, etm.count[DAY])
    np.testing.assert_allclose(mean, etm.etm[DAY], rtol=1e-6)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _serve(run: Path, port: int, *more: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    args = ["serve", "--run", str(run), "--live", "--network", "roads", "--port", str(port)]
    proc = subprocess.Popen(
        [sys.executable, "-c", "from cabbie.entry import main; main()", *args, *more],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert proc.stderr is not None
    for line in proc.stderr:
        if "serving" in line:
            assert "roads" in line and "live" in line
            threading.Thread(target=proc.stderr.read, daemon=True).start()
            return proc
    raise AssertionError(f"the server did not start: {proc.wait()}")


@pytest.mark.slow
def test_serve_live_on_roads_is_fed_by_cabbie_replay(city: Path, tmp_path: Path) -> None:
    """The commands: `cabbie serve --live --network roads`, `cabbie replay` into it, then
    GET /live and a route for a time of the replayed day."""
    run = _copy(city, tmp_path)
    port = _free_port()
    proc = _serve(run, port)
    try:
        days = TrafficMaps.load(Run(run).ttm).day
        url = f"http://127.0.0.1:{port}"
        r = CliRunner().invoke(cli_app, ["replay", "--run", str(run), "--day", str(days[DAY]),
                                         "--speed", "0", "--url", url])  # fmt: skip
        assert r.exit_code == 0, r.output
        with urllib.request.urlopen(url + "/live") as resp:
            report = json.loads(resp.read())
        assert report["network"] == "roads" and report["roads"]["trips_matched"] > 20
        road = load_road_service(run)
        body = {"origin": _mid(road, 3), "destination": _mid(road, 40),
                "depart": f"{days[DAY]}T08:50:00"}  # fmt: skip
        req = urllib.request.Request(url + "/route", data=json.dumps(body).encode(),
                                     headers={"content-type": "application/json"})  # fmt: skip
        with urllib.request.urlopen(req) as resp:
            answer = json.loads(resp.read())
        assert answer["information"]["day"] == "live" and answer["routes"][0]["reached"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait()


@pytest.mark.slow
def test_a_sigkill_during_a_batch_loses_no_fix_and_matches_no_trip_twice(
    city: Path, tmp_path: Path
) -> None:
    """The road service (a snapshot every 7 batches) is SIGKILLed while a replay posts, and
    restarted from its snapshot and the journal's tail; the replay sends its unanswered batch
    again. The counts, the matching's included, equal an uninterrupted state's."""
    run = _copy(city, tmp_path)
    road = load_road_service(city)
    day, fixes = _day(road)
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    proc = _serve(run, port, "--snapshot-every", "7")
    done: dict[str, Any] = {}
    killed = threading.Event()
    post = http_post(url + "/fixes")
    calls = itertools.count()

    def post_and_kill(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        if next(calls) == 20:  # the kill lands while the 21st batch is sent or applied
            threading.Timer(0.005, lambda: (proc.send_signal(signal.SIGKILL), killed.set())).start()
        return post(body, headers)

    def client() -> None:
        done["out"] = replay(fixes, post_and_kill, day=day, speed=0, give_up_s=120)

    sender = threading.Thread(target=client)
    sender.start()
    assert killed.wait(timeout=120)
    proc.wait()
    assert (run / "live" / "roads" / "snapshot.npz").exists()
    proc = _serve(run, port, "--snapshot-every", "7")
    try:
        sender.join(timeout=300)
        with urllib.request.urlopen(url + "/live") as r:
            after = json.loads(r.read())
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait()
    assert "out" in done and done["out"].retries >= 1  # the kill cut a batch off
    reference = LiveRoads.for_run(Run(city), road.net, road.known.grid)

    def apply(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        reference.apply(from_arrow_ipc(body), time.time())
        return 200, {}

    replay(fixes, apply, day=day, speed=0)
    ref = reference.summary()
    assert after["received"] == len(fixes) == ref["received"]
    for key in ("batches", "kept", "rejected_by_reason", "pending", "trips", "moves", "roads"):
        assert after[key] == ref[key], key
