"""Routers on roads: the road ``Known`` (line graph, edge maps, edge forecasts) and the routers
of the one protocol planning on it, on a small SUMO city matched onto its own network."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.errors import CabbieError
from cabbie.evaluation.roads import evaluate_roads
from cabbie.graph import line_graph, time_routes, times_to
from cabbie.known import Known, build_known, road_truth, with_true_last
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.routing.labels import label
from cabbie.routing.routers import (
    CurrentDijkstra,
    FadingDijkstra,
    ForecastDijkstra,
    HindsightDijkstra,
    Queries,
    Setting,
    States,
    TimeDependentOracle,
    edge_model_routers,
    fit_fade,
)
from cabbie.run import Run, write_npz
from cabbie.vin.edges import (
    EdgeConfig,
    EdgeCost,
    EdgeInputs,
    hop_diameter,
    soft_values,
    top_classes,
    turn_costs,
)
from cabbie.vin.edgetrain import EdgeSpec, train_edges
from roadcity import matched_city


@pytest.fixture(scope="module")
def road_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("libsumo")
    return matched_city(tmp_path_factory.mktemp("roads") / "run", days=10, fares_per_day=570)


def test_the_line_graph_turns_onto_every_edge_leaving_the_junction() -> None:
    # Junctions 0 - 1 - 2 both ways: edges 0: 0->1, 1: 1->0, 2: 1->2, 3: 2->1.
    g = line_graph([0, 1, 1, 2], [1, 0, 2, 1])
    assert list(zip(g.src.tolist(), g.dst.tolist(), strict=True)) == [
        (0, 1), (0, 2), (1, 0), (2, 3), (3, 1), (3, 2)
    ]  # fmt: skip
    assert g.cost_of.tolist() == g.dst.tolist() and g.edge_shape == (4,)
    no_u = line_graph([0, 1, 1, 2], [1, 0, 2, 1], uturns=False)
    assert list(zip(no_u.src.tolist(), no_u.dst.tolist(), strict=True)) == [(0, 2), (3, 1)]
    # A turn costs the edge turned onto: from edge 0 to edge 3 is edge 2 then edge 3.
    assert times_to(g, np.array([1.0, 2.0, 3.0, 4.0]), [3])[0].tolist() == [7.0, 8.0, 4.0, 0.0]
    with pytest.raises(ValueError, match="do not end in"):
        g.flat(np.zeros(6))


def test_a_network_that_records_its_turns_gets_only_those() -> None:
    u, v = [0, 1, 1, 2], [1, 0, 2, 1]
    g = line_graph(u, v, turns=[(3, 2), (0, 2), (3, 1)])  # no U-turn at 1 from edge 0
    assert list(zip(g.src.tolist(), g.dst.tolist(), strict=True)) == [(0, 2), (3, 1), (3, 2)]
    assert g.actions[0].tolist() == [0, -1] and g.cost_of.tolist() == [2, 1, 2]
    assert line_graph(u, v, uturns=False, turns=[(0, 2), (3, 2)]).n_edges == 1
    with pytest.raises(ValueError, match="do not meet"):
        line_graph(u, v, turns=[(0, 3)])  # edge 0 ends at 1, edge 3 starts at 2


def _known(run: Path) -> Known:
    return build_known(Run(run), "days", network="roads")


def _queries(k: Known, n: int = 40, seed: int = 0) -> Queries:
    rng = np.random.default_rng(seed)
    o, d = rng.integers(0, k.graph.n_nodes, (2, n))
    keep = o != d
    day = np.full(keep.sum(), 8)
    slot = rng.integers(0, len(k.slot_start), keep.sum())
    return Queries(o[keep], d[keep], day, slot, k.slot_start[slot] + 60.0)


def test_the_road_known_holds_the_line_graph_and_the_last_slots_edge_map(road_run: Path) -> None:
    k = _known(road_run)
    etm = EdgeMaps.load(Run(road_run).etm)
    assert k.network == "roads" and k.roads is not None
    assert k.graph.n_nodes == k.roads.n_edges == etm.etm.shape[-1]
    assert k.current.shape == etm.etm.shape and np.isfinite(k.current).all()
    # The current map of slot s is the GPS map of slot s - 1; slot 0 knows nothing.
    assert np.isnan(k.current_raw[:, 0]).all()
    np.testing.assert_array_equal(k.current_raw[:, 1:], etm.etm[:, :-1])
    seen = np.isfinite(k.current_raw)
    np.testing.assert_array_equal(k.current[seen], k.current_raw[seen])
    # A blank with no data anywhere reads its free-flow time.
    never = ~np.isfinite(etm.etm[k.fit_days]).any(axis=(0, 1))
    if never.any():
        assert np.allclose(k.current[0, 0, never], k.roads.free_time[never])
    measured = np.full(k.n_edges, 7.0)
    loop = k.with_current(8, 2, measured)
    assert (loop.current[8, 2:] == 7.0).all() and (loop.current[8, :2] == k.current[8, :2]).all()
    with pytest.raises(CabbieError, match="split of days only"):
        build_known(Run(road_run), "vehicles", network="roads")
    with pytest.raises(CabbieError, match="--network 'lanes'"):
        build_known(Run(road_run), "days", network="lanes")


def _valid(k: Known, route: np.ndarray) -> bool:
    net = k.roads
    assert net is not None
    return bool((net.v[route[:-1]] == net.u[route[1:]]).all())


def test_dijkstra_and_the_oracle_route_edge_by_edge_and_the_oracle_is_fastest(
    road_run: Path,
) -> None:
    k = _known(road_run)
    q = _queries(k)
    truth = road_truth(Run(road_run), EdgeMaps.load(Run(road_run).etm))
    assert truth is not None and np.isfinite(truth).all()
    routers = [CurrentDijkstra(), HindsightDijkstra("dijkstra-true-map", truth)]
    oracle = TimeDependentOracle(truth)
    assert oracle.uses_truth and not routers[0].uses_truth
    got = {r.method: r.plan(q, k) for r in [*routers, oracle]}
    for routes in got.values():
        assert all(p[0] == o and p[-1] == d and _valid(k, p) for p, o, d in
                   zip(routes, q.origin, q.dest, strict=True))  # fmt: skip
    # Dijkstra's route is the cheapest on the current map of the departure slot.
    cur = got["dijkstra"]
    for i in range(len(q)):
        cost = k.current[q.day[i], q.slot[i]]
        best = times_to(k.graph, cost, [q.dest[i]])[0, q.origin[i]]
        assert cost[cur[i][1:]].sum() == pytest.approx(best)
    timed = {
        m: time_routes(k.graph, truth, r, q.day, q.t0, slot_start=k.first_slot_s,
                       slot_s=k.slot_s).eta for m, r in got.items()
    }  # fmt: skip
    assert (timed[oracle.method] <= timed["dijkstra"] + 1e-6).all()
    assert (timed[oracle.method] <= timed["dijkstra-true-map"] + 1e-6).all()
    assert (timed[oracle.method] < timed["dijkstra"] - 1e-6).any()
    ranks = CurrentDijkstra().rank(
        States(q.day, q.slot, q.origin * 0, q.origin * 0, q.dest, node=q.origin), k, 2
    )
    first = k.graph.dst[k.graph.actions[q.origin, ranks[:, 0]]]
    assert (first == np.array([r[1] for r in cur])).all()


def test_an_edge_forecast_is_read_and_planned_on(road_run: Path) -> None:
    run = Run(road_run)
    etm = EdgeMaps.load(run.etm)
    truth = road_truth(run, etm)
    assert truth is not None
    split = run.split(len(etm.day))
    role = np.array(split.roles(len(etm.day)))
    path = run.road_forecast_npz("perfect")
    path.parent.mkdir(parents=True)
    write_npz(path, pred=truth, role=role, fold=np.where(role == "history", -1, 0))
    try:
        k = _known(road_run)
        assert set(k.forecasts) == {"perfect"}
        q = _queries(k, seed=1)
        fc = ForecastDijkstra("perfect").plan(q, k)
        hind = HindsightDijkstra("dijkstra-true-map", truth).plan(q, k)
        assert all(np.array_equal(a, b) for a, b in zip(fc, hind, strict=True))
        write_npz(path, pred=truth[:, :, :5], role=role, fold=np.where(role == "history", -1, 0))
        with pytest.raises(CabbieError, match="edge maps"):
            _known(road_run)
    finally:
        path.unlink()


def _with_maps(k: Known, z: np.ndarray) -> Known:
    """Return ``k`` with an HA forecast of twice the free-flow times and the GPS map of slot t
    at HA x exp(z[day, t]) (so the current map of slot s is that of s - 1)."""
    assert k.roads is not None
    ha = np.broadcast_to(2.0 * k.roads.free_time, z.shape).copy()
    raw = np.full(z.shape, np.nan)
    raw[:, 1:] = (ha * np.exp(z))[:, :-1]
    return replace(k, current_raw=raw, current=k.filled(raw), forecasts={"ha": ha})


def test_the_fading_dijkstra_learns_how_long_a_deviation_lasts_and_plans_on_it(
    road_run: Path,
) -> None:
    k = _known(road_run)
    rng = np.random.default_rng(4)
    # Deviations from history that halve every slot (AR(1), rho 0.5) over 12 slots of every
    # day: the fit finds beta[k] = 0.5 ** (k + 1), the current map being a slot old.
    z = rng.normal(0.0, 0.3, (k.current.shape[0], 12, k.n_edges))
    for t in range(1, z.shape[1]):
        z[:, t] += 0.5 * z[:, t - 1]
    ar = replace(_with_maps(k, z), fit_days=np.arange(z.shape[0]))
    beta = fit_fade(ar)
    np.testing.assert_allclose(beta[:3], [0.5, 0.25, 0.125], atol=0.04)
    d, s = 8, 2
    want = ar.forecasts["ha"][d, s + 1] * np.exp(beta[1] * z[d, s - 1])
    np.testing.assert_allclose(FadingDijkstra().expected(ar, d, s)[s + 1], want, rtol=1e-9)
    q = _queries(k, seed=2)
    later = q.slot >= 1  # slot 0 has no current map
    q = Queries(q.origin[later], q.dest[later], q.day[later], q.slot[later], q.t0[later])
    # Today as usual: the fading router plans on history (the same times every slot here).
    usual = _with_maps(k, np.zeros(k.current.shape))
    assert fit_fade(usual)[0] == 0.0
    fade = FadingDijkstra().plan(q, usual)
    assert all(np.array_equal(a, b) for a, b in
               zip(fade, ForecastDijkstra("ha").plan(q, usual), strict=True))  # fmt: skip
    # A deviation that lasts all day (each edge its own): beta 1, the current map throughout.
    lasting = _with_maps(k, np.broadcast_to(rng.normal(0, 0.5, k.current.shape[::2])[:, None],
                                            k.current.shape))  # fmt: skip
    np.testing.assert_allclose(fit_fade(lasting)[0], 1.0)  # 3 slots: one horizon to fit
    fade = FadingDijkstra().plan(q, lasting)
    now = CurrentDijkstra().plan(q, lasting)
    assert all(np.array_equal(a, b) for a, b in zip(fade, now, strict=True))
    assert not all(np.array_equal(a, b) for a, b in
                   zip(now, ForecastDijkstra("ha").plan(q, lasting), strict=True))  # fmt: skip
    assert all(p[0] == o and p[-1] == e and _valid(k, p) for p, o, e in
               zip(fade, q.origin, q.dest, strict=True))  # fmt: skip


def _write_forecast(run: Run, name: str, pred: np.ndarray) -> None:
    role = np.array(run.split(pred.shape[0]).roles(pred.shape[0]))
    path = run.road_forecast_npz(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_npz(path, pred=pred, role=role, fold=np.where(role == "history", -1, 0))


def test_an_untrained_planner_costs_the_current_time_and_a_price_per_turn(road_run: Path) -> None:
    k = _known(road_run)
    for kind in ("maxent", "vin"):
        cfg = EdgeConfig(kind, None, top_classes(k.roads))
        x = EdgeInputs(k, cfg)
        cost = turn_costs(EdgeCost(cfg), x, 8)  # [slot, T]
        want = x.floor + k.current[8][:, k.graph.dst] / x.tau + np.log1p(np.exp(-4.0))
        np.testing.assert_allclose(cost, want, rtol=1e-5)
    # Soft values fall to 0 at the destination and are finite once enough sweeps reached it.
    v = soft_values(k.graph, torch.from_numpy(cost[:1]), torch.tensor([3]), hop_diameter(k.graph))
    assert float(v[0, 3]) == 0.0 and bool((v < 1e5).all())


@pytest.mark.slow
def test_road_planners_train_evaluate_and_are_kept(road_run: Path) -> None:
    run = Run(road_run)
    truth = road_truth(run, EdgeMaps.load(run.etm))
    assert truth is not None
    _write_forecast(run, "perfect", truth)
    _write_forecast(run, "slow", truth * 1.5)
    try:
        for args in (["maxent", "--epochs", "2"], ["train", "--forecast", "perfect",
                                                    "--epochs", "2"]):  # fmt: skip
            res = CliRunner().invoke(app, [*args, "--run", str(road_run), "--network", "roads"])
            assert res.exit_code == 0, res.output
        out = run.road_models_root
        assert {p.name for p in out.iterdir()} == {"maxent-irl", "perfect-vin"}
        m = json.loads((out / "perfect-vin" / "metrics.json").read_text())
        # Training raised the validation likelihood from the untrained start.
        assert m["log"][0]["val_loglik"] < max(r["val_loglik"] for r in m["log"][1:])
        assert m["val"]["loglik"] >= m["log"][0]["val_loglik"] and 0 < m["test"]["top1"] <= 1
        before = (out / "perfect-vin" / "weights.npz").stat().st_mtime_ns
        train_edges(road_run, EdgeSpec(kind="vin", forecast="perfect", epochs=2))
        assert (out / "perfect-vin" / "weights.npz").stat().st_mtime_ns == before  # kept
        res = CliRunner().invoke(app, ["evaluate", "--run", str(road_run), "--network", "roads"])
        assert res.exit_code == 0, res.output
    finally:  # the forecasts and the planner trained on one go: later tests see the run as made
        run.road_forecast_npz("perfect").unlink()
        run.road_forecast_npz("slow").unlink()
        shutil.rmtree(run.road_models_root / "perfect-vin", ignore_errors=True)
    rep = run.road_report_dir
    r = json.loads((rep / "results.json").read_text())
    methods = r["methods"]
    assert {"td-oracle", "driver", "dijkstra", "dijkstra-perfect", "dijkstra-slow",
            "maxent-irl", "perfect-vin"} <= set(methods)  # fmt: skip
    assert "dijkstra-predicted" not in methods  # the LSTM's name: there is no LSTM forecast
    # The VIN is compared with Dijkstra on its own forecast.
    own = r["vs_forecast_dijkstra"]["perfect-vin"]
    # Paired over the cases both scored (training is not bit-reproducible across torch
    # threads, so a 2-epoch planner may miss a destination now and then).
    routes = pq.read_table(rep / "routes.parquet").to_pandas()
    regret = {m: routes[routes["method"] == m].groupby("trip_id")["regret"].mean()
              for m in ("perfect-vin", "dijkstra-perfect")}  # fmt: skip
    both = int(np.isfinite(regret["perfect-vin"] - regret["dijkstra-perfect"]).sum())
    assert own["dijkstra"] == "dijkstra-perfect"
    assert own["all"]["n"] == both > 0.9 * r["cases"]
    agree = r["driver_agreement"]
    assert agree["trips"] > r["cases"] and agree["same_day"]["pairs"] <= agree["any_day"]["pairs"]
    for kind in ("same_day", "any_day"):
        a = agree[kind]
        assert a["pairs"] == 0 or (0 < a["match"] <= 1 and a["routers"]["driver"] == 1.0)
    assert r["truth"] and r["reference"] == "perfect-vin" and r["cases"] > 50
    oracle = methods["td-oracle"]["all"]
    assert oracle["regret"]["mean"] == 0.0 and oracle["success"]["mean"] == 1.0
    assert methods["td-oracle"]["hindsight"] and not methods["perfect-vin"]["hindsight"]
    for name, row in methods.items():
        a = row["all"]
        assert a["regret"]["mean"] >= -1e-9, name  # nothing beats the oracle on its maps
        if name == "driver":
            assert a["match"]["mean"] == pytest.approx(1.0)
    b = r["vs_dijkstra"]["maxent-irl"]["all"]
    assert b["lo"] <= b["diff"] <= b["hi"] and b["n"] > 0
    routes = pq.read_table(rep / "routes.parquet")
    ids = set(EdgeMaps.load(run.etm).edge_id.tolist())
    first = routes.filter(pc.equal(routes["method"], "dijkstra")).slice(0, 20)
    assert all(set(e) <= ids and len(e) >= 2 for e in first["edges"].to_pylist())
    assert routes.num_rows == r["cases"] * sum(row["seeds"] for row in methods.values())
    assert "| Dijkstra |" in (rep / "report.md").read_text()


def test_road_commands_without_roads_or_with_a_bad_network_are_one_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["evaluate", "--run", str(tmp_path), "--network", "lanes"])
    assert res.exit_code != 0 and "--network 'lanes'" in res.output
    assert "Traceback" not in res.output


def test_the_road_service_answers_osrm_like_routes_along_the_edges(road_run: Path) -> None:
    from fastapi.testclient import TestClient

    from cabbie.serve.roads import create_road_app, load_road_service

    service = load_road_service(road_run)
    client = TestClient(create_road_app(service))
    net = service.net
    meta = client.get("/methods").json()
    assert meta["default"] == "dijkstra" or meta["default"] in service.routers
    assert {m["name"]: m["hindsight"] for m in meta["methods"]}["td-oracle"] is True
    # From the middle of edge 3 to the middle of edge 40.
    mid = [net.offset[e] + (net.offset[e + 1] - net.offset[e]) // 2 for e in (3, 40)]
    o, d = ({"lon": float(net.shape_lon[i]), "lat": float(net.shape_lat[i])} for i in mid)
    body = {"origin": o, "destination": d, "depart": f"{meta['days'][8]}T08:30:00",
            "method": "dijkstra", "compare": ["td-oracle"]}  # fmt: skip
    res = client.post("/route", json=body)
    assert res.status_code == 200, res.text
    j = res.json()
    assert j["code"] == "Ok" and [w["edge"] for w in j["waypoints"]] == [
        net.edge_id[3],
        net.edge_id[40],
    ]
    ids = list(net.edge_id)
    for r in j["routes"]:
        steps = r["legs"][0]["steps"]
        edges = [ids.index(s["edge"]) for s in steps]
        assert r["reached"] and edges[-1] == 40
        assert net.u[edges[0]] == net.v[3] and (net.v[edges[:-1]] == net.u[edges[1:]]).all()
        assert r["distance"] == pytest.approx(net.length[edges].sum(), abs=0.1)
        assert r["duration"] == pytest.approx(sum(s["duration"] for s in steps), abs=0.5)
        coords = r["geometry"]["coordinates"]
        assert coords[0] == [net.shape_lon[net.offset[edges[0]]],
                             net.shape_lat[net.offset[edges[0]]]]  # fmt: skip
        assert r["hindsight"] == (r["method"] == "td-oracle")
    bad = client.post("/route", json={**body, "depart": "2020-01-01T08:30:00"})
    assert bad.status_code == 422 and bad.json()["detail"][0]["field"] == "depart"
    # The live work's one error shape, for every status (serve.errors).
    for res, status, code in (
        (bad, 422, "invalid_field"),
        (client.post("/route", content=b"{", headers={"content-type": "application/json"}),
         400, "malformed_json"),
        (client.get("/nowhere"), 404, "not_found"),
        (client.get("/route"), 405, "method_not_allowed"),
        (client.post("/route", json={**body, "origin": {"lon": "x"}}), 422, "invalid_field"),
    ):  # fmt: skip
        assert res.status_code == status, res.text
        assert set(res.json()) == {"message", "code", "detail"} and res.json()["code"] == code
    now = client.post("/route", json={k: v for k, v in body.items() if k != "depart"})
    assert now.status_code == 422 and "need serve --live" in now.json()["message"]
    far = client.post("/route", json={**body, "origin": {"lon": 10.0, "lat": 10.0}})
    assert far.status_code == 422 and "from the nearest road" in far.json()["message"]
    unknown = client.post("/route", json={**body, "method": "nope"}).json()
    assert unknown["detail"][0]["field"] == "method"
    assert len(client.get("/network").json()["features"]) == net.n_edges


def test_hindsight_demonstrations_follow_the_fastest_route_on_the_gps_maps(road_run: Path) -> None:
    from cabbie.vin.edgetrain import edge_demos, hindsight_demos

    run, k = Run(road_run), _known(road_run)
    drivers = edge_demos(run, k)
    td = hindsight_demos(run, k, drivers)
    test = drivers.role == "test"
    # Test trips keep the drivers' decisions; fit and val trips get the fastest routes'.
    np.testing.assert_array_equal(td.node[td.role == "test"], drivers.node[test])
    learn = np.isin(td.role, ("fit", "val"))
    assert learn.any() and set(td.trip_id[learn]) <= set(drivers.trip_id[~test])
    own = k.filled(EdgeMaps.load(run.etm).etm.astype(float))
    g = k.graph
    for trip in np.unique(td.trip_id[learn])[:20]:
        sel = td.trip_id == trip
        nodes, acts = td.node[sel], td.action[sel]
        nxt = g.dst[g.actions[nodes, acts]]
        assert (nxt[:-1] == nodes[1:]).all() and nxt[-1] == td.dest[sel][0]  # one chain
        # No single edge swap makes it faster on the maps it was planned on: compare with
        # the static fastest route on the departure slot's map (never faster than the TD one).
        day, slot = td.day[sel][0], td.slot[sel][0]
        t0 = k.slot_start[slot] + k.slot_s / 2
        path = np.r_[nodes, nxt[-1]]
        td_time = time_routes(g, own, [path], [day], [t0], slot_start=k.first_slot_s,
                              slot_s=k.slot_s).eta[0]  # fmt: skip
        static = CurrentDijkstra().plan(Queries(nodes[:1], nxt[-1:], np.array([day]),
                                                np.array([slot]), np.array([t0])),
                                        replace(k, current=own))[0]  # fmt: skip
        st_time = time_routes(g, own, [static], [day], [t0], slot_start=k.first_slot_s,
                              slot_s=k.slot_s).eta[0]  # fmt: skip
        assert td_time <= st_time + 1e-6
    with pytest.raises(CabbieError, match="--demos 'oracle'"):
        EdgeSpec(demos="oracle")
    assert EdgeSpec(demos="hindsight", forecast="ha").name == "ha-vin-td"


def test_similar_trips_pair_on_the_same_edges_and_close_departures() -> None:
    from cabbie.evaluation.agreement import WINDOW_S, route_match, similar_pairs

    origin = np.array([1, 1, 1, 1, 2])
    dest = np.array([5, 5, 5, 6, 5])
    day = np.array([0, 0, 1, 0, 0])
    t0 = np.array([0.0, WINDOW_S, -10.0, 0.0, 0.0])
    pairs = {tuple(p) for p in similar_pairs(origin, dest, day, t0, same_day=True).tolist()}
    assert pairs == {(0, 1), (1, 0)}  # trip 2: another day; 3 and 4: other edges
    any_day = {tuple(p) for p in similar_pairs(origin, dest, day, t0, same_day=False).tolist()}
    assert any_day == {(0, 1), (1, 0), (0, 2), (2, 0)}  # trips 1 and 2: 1210 s apart
    length = np.array([1.0, 2.0, 3.0, 4.0])
    share, precision, recall = route_match(np.array([0, 1]), np.array([1, 2, 3]), length)
    assert share == pytest.approx(2 / 9) and precision == 0.5 and recall == pytest.approx(1 / 3)


def test_a_road_planner_saved_before_the_clock_feature_loads_without_it(tmp_path: Path) -> None:
    from cabbie.run import ArtifactError, write_json
    from cabbie.vin.edges import n_features
    from cabbie.vin.edgetrain import CONFIG, WEIGHTS, load_edge_model

    old = EdgeConfig("vin", "ha", ("primary",))
    assert n_features(replace(old, clock=True)) == n_features(old) + 2
    weights = {k: v.numpy() for k, v in EdgeCost(old).state_dict().items()}
    write_npz(tmp_path / WEIGHTS, **weights)
    model = {k: v for k, v in old.__dict__.items() if k != "clock"}
    spec = {k: v for k, v in EdgeSpec(forecast="ha").__dict__.items() if k != "clock"}
    write_json(tmp_path / CONFIG, {"spec": spec, "model": {**model, "classes": ["primary"]}})
    loaded, got = load_edge_model(tmp_path)
    assert not loaded.cfg.clock and got.name == "ha-vin" and not got.clock
    assert EdgeSpec(forecast="ha", clock=True, demos="hindsight").name == "ha-vin-clock-td"
    # A config of a newer cabbie (a spec field this one does not know) or a broken one: refused
    # in one line naming the file, never half-read.
    for broken in ({"spec": {**spec, "horizon": 3}}, {"model": {"kind": "vin"}}):
        write_json(tmp_path / CONFIG, {"spec": spec, "model": {**model, "classes": ["primary"]},
                                       **broken})  # fmt: skip
        with pytest.raises(ArtifactError, match=r"config\.json: not a road planner's config"):
            load_edge_model(tmp_path)


def test_other_vehicles_are_ingested_matched_and_scored_on_roads_as_the_runs_own(
    road_run: Path, tmp_path: Path
) -> None:
    """`evaluate --network roads --test-input`: the fixes of a third of the vehicles, ingested,
    matched and scored through the external path, give exactly the routes and scores the run's
    own evaluation gives those vehicles' test trips (the same code, RUN's routers and maps)."""
    # A copy without the models other tests leave (one reads a forecast they remove again).
    run = Run(tmp_path / "run")
    shutil.copytree(road_run, run.root, ignore=shutil.ignore_patterns("models", "external"))
    own = evaluate_roads(run)
    fixes = pq.read_table(run.root / "input" / "fixes.parquet")
    vehicles = sorted(set(fixes["vehicle_id"].to_pylist()))[::3]
    held = tmp_path / "held.parquet"
    pq.write_table(fixes.filter(pc.is_in(fixes["vehicle_id"], pa.array(vehicles))), held)
    args = ["evaluate", "--run", str(run.root), "--network", "roads", "--test-input", str(held)]
    for _ in range(2):  # the second time every stage is kept, the report written again
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 0, res.output
    ext = Run(run.external_dir("held"))
    r = json.loads((ext.road_report_dir / "results.json").read_text())
    assert r["external"]["run"] == str(ext.root) and r["external"]["trips_matched"] > 0
    assert set(r["methods"]) == set(own["methods"]) and "dijkstra" in r["methods"]
    # The run's own test trips of those vehicles, and the routes every router gave them.
    trips = pq.read_table(run.trips, columns=["trip_id", "vehicle_id"])
    names = pa.array([str(v) for v in vehicles])  # the ingest writes vehicle ids as text
    of_held = trips.filter(pc.is_in(trips["vehicle_id"], names))
    mine = set(of_held["trip_id"].to_pylist())

    def routes(path: Path, keep: set[int] | None) -> set[tuple[str, float, tuple[str, ...]]]:
        t = pq.read_table(path).to_pylist()
        return {(x["model"], x["depart_utc"].timestamp(), tuple(x["edges"])) for x in t
                if keep is None or x["trip_id"] in keep}  # fmt: skip

    got = routes(ext.road_report_dir / "routes.parquet", None)
    assert got and got == routes(run.road_report_dir / "routes.parquet", mine)
    assert r["cases"] == len(got) // sum(m["seeds"] for m in r["methods"].values())
    assert (
        r["cases"] < own["cases"]
        and "Trips of other vehicles" in (ext.road_report_dir / "report.md").read_text()
    )
    # Bad input: one line, no traceback.
    for bad, words in ((tmp_path / "none.parquet", "none.parquet"),):
        res = CliRunner().invoke(app, [*args[:-1], str(bad)])
        assert res.exit_code != 0 and words in res.output and "Traceback" not in res.output
    bare = tmp_path / "bare"
    bare.mkdir()
    res = CliRunner().invoke(app, ["evaluate", "--run", str(bare), "--network", "roads",
                                   "--test-input", str(held)])  # fmt: skip
    assert res.exit_code != 0 and "cabbie match" in res.output and "Traceback" not in res.output


@pytest.mark.slow
def test_the_validation_scoring_script_scores_every_router_on_validation_days(
    road_run: Path,
) -> None:
    """bench/road_val.py (where road settings are chosen) runs on a road run and scores the
    routers on validation trips only."""
    script = Path(__file__).resolve().parents[1] / "bench" / "road_val.py"
    run = Run(road_run)
    etm = EdgeMaps.load(run.etm).etm.astype(np.float64)
    _write_forecast(run, "ha", np.where(np.isfinite(etm), etm * 1.1, np.nan))
    try:
        res = subprocess.run(
            [sys.executable, str(script), str(road_run), "--max-cases", "30", "--fade", "2,fitted"],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
    finally:
        run.road_forecast_npz("ha").unlink()
    assert res.returncode == 0, res.stdout + res.stderr
    for fade in ("dijkstra-fade-2", "dijkstra-fade-fitted", "dijkstra-fade"):
        assert re.search(rf"^{fade} +\d+\.\d%", res.stdout, flags=re.MULTILINE), res.stdout
    assert re.search(r"^dijkstra-fade-2 minus dijkstra: all [+-]", res.stdout, re.MULTILINE)
    assert re.search(r"^fitted fade beta\[k\]: (\d\.\d{3} ?){6}$", res.stdout, re.MULTILINE)
    assert re.search(r": \d+ validation trips \(\d+ peak\), scored on true edge maps$",
                     res.stdout, flags=re.MULTILINE), res.stdout  # fmt: skip
    for router in ("td-oracle", "dijkstra"):
        assert re.search(rf"^{router} +\d+\.\d%", res.stdout, flags=re.MULTILINE), res.stdout


def test_a_planner_trained_on_true_current_maps_is_a_ceiling_offline_and_drives_on_the_loops(
    road_run: Path,
) -> None:
    """``--current true``: trained on the true last-slot edge maps (the closed loop's kind of
    current map); offline it reads them (flagged), given the caller's own map it reads none."""
    run = Run(road_run)
    spec = EdgeSpec(kind="vin", forecast=None, epochs=1, demos="hindsight", current="true")
    assert spec.name == "vin-td-now-true" and "true last-slot map" in label("ha-vin-td-now-true")
    assert (
        label(spec.name)
        == "Current-map VIN (trained on fastest routes, true last-slot map as current map)"
    )
    k = _known(road_run)
    truth = road_truth(run, EdgeMaps.load(run.etm))
    assert truth is not None
    try:
        assert train_edges(run, spec)["name"] == spec.name
        ways = {"offline": (truth, True, False), "loop": (truth, True, True),
                "gps": (None, False, False)}  # fmt: skip
        mine = {  # offline (the truth handed over), in the loop, and on a run without truth
            how: [r for r in edge_model_routers(Setting(run, k, sc, has, [], live), maxent=False)
                  if r.name == spec.name]
            for how, (sc, has, live) in ways.items()
        }  # fmt: skip
        assert mine["offline"][0].uses_truth and not mine["loop"][0].uses_truth
        assert not mine["gps"]
        q = _queries(k, seed=3)
        ceiling = mine["offline"][0].plan(q, k)
        given = mine["loop"][0].plan(q, with_true_last(k, truth))
        assert all(np.array_equal(a, b) for a, b in zip(ceiling, given, strict=True))
        own = mine["loop"][0].plan(q, k)  # the GPS current map: other routes somewhere
        assert not all(np.array_equal(a, b) for a, b in zip(ceiling, own, strict=True))
    finally:
        shutil.rmtree(run.road_models_root / spec.name, ignore_errors=True)
    res = CliRunner().invoke(
        app, ["train", "--run", str(road_run), "--network", "roads", "--current", "own"]
    )
    assert res.exit_code != 0 and "--current 'own' on roads" in res.output
    assert "Traceback" not in res.output
