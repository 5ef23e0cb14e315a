"""The closed loop (``cabbie loop``): grid routes -> road routes, the results' intervals, the
bad-input errors, and a tiny SUMO city end to end (scenario -> ingest -> model -> loop, then a
re-run that simulates nothing). The SUMO parts skip when the ``sumo`` extra is missing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.grid import Grid

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from cabbie.simulate.sumo.loop import EQUILIBRIUM, FREE_FLOW, SUMO, Window
from cabbie.simulate.sumo.loop_job import LoopConfig, summarise, trip_times
from cabbie.simulate.sumo.loop_routes import (
    RoadGraph,
    corridor,
    corridor_route,
    fastest_route,
    road_graph,
)
from cabbie.simulate.sumo.roads import Network

M_PER_DEG = 6_371_000.0 * math.pi / 180.0


def _grid() -> Grid:
    """A 3x3 grid of about 1 km cells."""
    return Grid(116.0, 40.0, 116.0 + 3 * 1000 / (M_PER_DEG * math.cos(math.radians(40.015))),
                40.0 + 3 * 1000 / M_PER_DEG, rows=3, cols=3)  # fmt: skip


def _at(grid: Grid, row: float, col: float) -> tuple[float, float]:
    lon = grid.min_lon + col * (grid.max_lon - grid.min_lon) / grid.cols
    lat = grid.max_lat - row * (grid.max_lat - grid.min_lat) / grid.rows
    return lon, lat


def _net(grid: Grid, segments: list[tuple[tuple[float, float], tuple[float, float]]]) -> Network:
    """A net of straight edges between (row, col) points, 10 pieces each."""
    cols: dict[str, list[float]] = {k: [] for k in ("edge", "lon", "lat", "e", "n", "len")}
    length = []
    ends = []
    for i, (a, b) in enumerate(segments):
        (lon0, lat0), (lon1, lat1) = _at(grid, *a), _at(grid, *b)
        seg = 1000.0 * math.hypot(b[0] - a[0], b[1] - a[1])
        f = (np.arange(10) + 0.5) / 10
        cols["edge"] += [i] * 10
        cols["lon"] += list(lon0 + f * (lon1 - lon0))
        cols["lat"] += list(lat0 + f * (lat1 - lat0))
        cols["e"] += [1.0] * 10
        cols["n"] += [0.0] * 10
        cols["len"] += [seg / 10] * 10
        length.append(seg)
        ends.append((lon1, lat1))
    n = len(segments)
    return Network(
        edges=tuple(f"e{i}" for i in range(n)),
        length=np.array(length),
        speed=np.full(n, 10.0),
        lanes=np.ones(n, dtype=np.int64),
        radius=np.zeros(n),
        end_lon=np.array([e[0] for e in ends]),
        end_lat=np.array([e[1] for e in ends]),
        piece_edge=np.array(cols["edge"], dtype=np.int64),
        piece_lon=np.array(cols["lon"]),
        piece_lat=np.array(cols["lat"]),
        piece_east=np.array(cols["e"]),
        piece_north=np.array(cols["n"]),
        piece_len=np.array(cols["len"]),
    )


def _two_ways() -> tuple[Grid, Network, RoadGraph]:
    """From cell (1,0) to (1,2): a fast way through the north row, a slow one along row 1."""
    grid = _grid()
    segments = [
        ((1.5, 0.1), (1.5, 0.9)),  # 0: start, in cell (1, 0)
        ((1.5, 1.1), (1.5, 1.9)),  # 1: the middle row, cell (1, 1)
        ((0.5, 0.1), (0.5, 1.9)),  # 2: the north row, cells (0, 0) and (0, 1)
        ((1.5, 2.1), (1.5, 2.9)),  # 3: the end, cell (1, 2)
    ]
    net = _net(grid, segments)
    g = road_graph(grid, net, [(0, 1), (1, 3), (0, 2), (2, 3)])
    return grid, net, g


def test_the_road_route_stays_in_the_grid_routes_corridor_even_when_slower() -> None:
    grid, _, g = _two_ways()
    tt = np.array([10.0, 500.0, 20.0, 10.0])  # the middle road is slow
    assert fastest_route(g, tt, 0, 3) == [0, 2, 3]  # unrestricted: the north road
    middle = [grid.node(1, 0), grid.node(1, 1), grid.node(1, 2)]
    path, inside = corridor_route(g, tt, middle, 0, 3)
    assert path == [0, 1, 3] and inside
    north = [grid.node(1, 0), grid.node(0, 0), grid.node(0, 1), grid.node(1, 2)]
    path, inside = corridor_route(g, np.array([10.0, 1.0, 500.0, 10.0]), north, 0, 3)
    assert path == [0, 2, 3] and inside  # the corridor, not the faster middle road


def test_no_road_in_the_corridor_falls_back_to_the_penalised_fastest_path() -> None:
    grid, net, g = _two_ways()
    south = [grid.node(1, 0), grid.node(2, 1), grid.node(1, 2)]  # no road runs there
    assert not corridor(g, south)[[1, 2]].any()
    path, inside = corridor_route(g, np.array([10.0, 50.0, 20.0, 10.0]), south, 0, 3)
    assert path == [0, 2, 3] and not inside  # every way is outside: the fastest one
    # The middle road is in this corridor but leads nowhere: the fallback leaves it.
    dead_end = road_graph(grid, net, [(0, 1), (0, 2), (2, 3)])
    middle = [grid.node(1, 0), grid.node(1, 1), grid.node(1, 2)]
    assert corridor_route(dead_end, np.array([10.0, 1.0, 20.0, 10.0]), middle, 0, 3) == (
        [0, 2, 3],
        False,
    )
    disconnected = road_graph(grid, net, [(0, 1)])
    assert corridor_route(disconnected, np.ones(4), south, 0, 3) == (None, False)


def _sims() -> dict[tuple[int, int, str, float], dict[str, object]]:
    """Two trips a, b; SUMO's routing takes 100 and 200 s, the cabbie router 90 and 150 s."""
    times = {SUMO: (100, 200), "vin": (90, 150), EQUILIBRIUM: (120, 260), FREE_FLOW: (130, 250)}
    out: dict[tuple[int, int, str, float], dict[str, object]] = {}
    for s, (a, b) in times.items():
        out[(9, 0, s, 50.0)] = {"vehicles": ["a", "b"], "depart": [0.0, 10.0],
                                "arrive": [float(a), 10.0 + b]}  # fmt: skip
    return out


def test_results_pair_the_same_trips_and_give_the_saving_with_its_interval() -> None:
    w = Window(0.0, 0.0, 100.0, 1000.0)
    res = summarise(_sims(), LoopConfig(routers=("vin",), shares=(50.0,), seeds=1), [9], ["vin"], w)
    row = next(r for r in res["rows"] if r["strategy"] == "vin")
    assert row["trips"] == 2 and row["mean_s"] == pytest.approx(120.0)
    s = row["saved_vs_sumo"]
    assert s["diff"] == pytest.approx(30.0) and s["n"] == 2  # (10 + 50) / 2
    assert s["lo"] <= 10.0 + 1e-9 and s["hi"] >= 50.0 - 1e-9
    assert s["pct"] == pytest.approx(100 * 30 / 150)
    assert row["saved_vs_equilibrium"]["diff"] == pytest.approx(70.0)
    json.dumps(res)  # the schema is plain JSON
    assert {"config", "days", "window", "strategies", "rows"} <= set(res)


def test_a_trip_still_driving_at_the_stop_counts_until_the_stop() -> None:
    sim = {"vehicles": ["a", "b", "c"], "depart": [0.0, 100.0, None], "arrive": [50.0, None, None]}
    tt = trip_times(sim, 400.0)
    assert tt["a"] == 50.0 and tt["b"] == 300.0 and math.isnan(tt["c"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--share", "0"], "--share 0: need a percentage in (0, 100]"),
        (["--share", "150"], "--share 150"),
        (["--share", "x"], "is not a number"),
        (["--seeds", "0"], "--seeds 0"),
        (["--days", "some"], "--days some"),
    ],
)
def test_bad_options_are_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    res = CliRunner().invoke(app, ["loop", "--run", str(tmp_path), *args])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output


def test_a_run_without_a_sumo_scenario_is_one_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["loop", "--run", str(tmp_path)])
    assert res.exit_code == 2 and "no SUMO scenario" in res.output
    assert "cabbie simulate sumo" in res.output and "Traceback" not in res.output


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny SUMO city of 10 days (1 hour each) with its split of days."""
    from cabbie.run import Run
    from cabbie.simulate.sumo import scenario
    from cabbie.simulate.sumo.config import tiny_spider

    cfg = tiny_spider(days=10, fares_per_day=570, incidents_per_day=1.0)
    run = tmp_path_factory.mktemp("loop") / "run"
    scenario.simulate_sumo(cfg, run, say=lambda m: None)
    Run(run).split(10)
    return run


def test_an_unknown_router_or_window_is_one_line(tiny_run: Path) -> None:
    def loop(*args: str) -> str:
        res = CliRunner().invoke(app, ["loop", "--run", str(tiny_run), "--window", "8-8.75", *args])
        assert res.exit_code == 2 and "Traceback" not in res.output
        return res.output

    assert "--router nope: the loop drives one of" in loop("--router", "nope")
    assert "hindsight" in loop("--router", "td-oracle")
    assert "none trained" in loop("--router", "maxent-irl")
    assert "--window 8-10: need within 8-9" in loop("--window", "8-10")


def test_a_tiny_city_loop_end_to_end_then_resumed(tiny_run: Path) -> None:
    from cabbie.maxent.train import train_maxent
    from cabbie.simulate.sumo import loop_job

    train_maxent(tiny_run, epochs=1)  # the quick model
    args = ["loop", "--run", str(tiny_run), "--router", "maxent-irl,dijkstra",
            "--share", "5,50", "--seeds", "2", "--days", "1", "--window", "8-8.75"]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    results = json.loads((tiny_run / "loop" / "results.json").read_text())
    assert results["strategies"] == [SUMO, EQUILIBRIUM, FREE_FLOW, "maxent-irl", "dijkstra"]
    # 2 seeds x (1 equilibrium + 2 shares x 4 strategies)
    assert results["simulated"] == 18
    rows = {(r["strategy"], r["share"]): r for r in results["rows"]}
    assert rows[("maxent-irl", 50.0)]["trips"] > rows[("maxent-irl", 5.0)]["trips"] > 0
    for (s, _), r in rows.items():
        assert r["mean_s"] > 0
        if s != SUMO:
            b = r["saved_vs_sumo"]
            assert b["lo"] <= b["diff"] <= b["hi"]
    sims = sorted((tiny_run / "loop" / "sims").glob("*.json"))
    routed = json.loads(next(p for p in sims if "dijkstra-p50" in p.name).read_text())
    assert routed["corridor"] + routed["fallback"] > 0  # cabbie's routes were driven
    assert 0 < rows[("dijkstra", 50.0)]["corridor_length"] <= 1
    assert rows[(SUMO, 50.0)]["in_corridor"] is None
    report = tiny_run / "report"
    assert (report / "loop.png").exists() is False and (report / "loop_saved.png").exists()
    assert "Closed loop" in (report / "loop.md").read_text()
    assert "<table>" in (report / "loop.html").read_text()

    def no_sim(*a: object, **k: object) -> None:
        raise AssertionError("a simulation ran again")

    real = loop_job.simulate_loop
    loop_job.simulate_loop = no_sim  # type: ignore[assignment]
    try:
        again = CliRunner().invoke(app, args)
    finally:
        loop_job.simulate_loop = real
    assert again.exit_code == 0, again.output
    assert json.loads((tiny_run / "loop" / "results.json").read_text())["simulated"] == 0


def _turns(arcs: list[tuple[int, int]], n: int = 5) -> RoadGraph:
    from scipy.sparse import csr_matrix

    a = np.array(arcs, dtype=np.int64)
    return RoadGraph(n, a[:, 0], a[:, 1], csr_matrix((n, 1)), np.zeros(n, dtype=np.int64))


def test_a_turn_sumo_does_not_connect_is_repaired_back_onto_the_plan() -> None:
    from cabbie.simulate.sumo.loop_roads import arcs, repair

    tt = np.array([10.0, 10.0, 10.0, 30.0, 10.0])
    g = _turns([(0, 1), (1, 3), (3, 2), (2, 4)])  # no turn 1 -> 2: round by 3
    route = repair([0, 1, 2, 4], g, arcs(g), tt)
    assert route.edges == [0, 1, 3, 2, 4] and route.repairs == 1
    # A way from 1 straight to the plan's last edge costs less than the detour through 2.
    g = _turns([(0, 1), (1, 3), (3, 2), (2, 4), (1, 4)])
    assert repair([0, 1, 2, 4], g, arcs(g), tt).edges == [0, 1, 4]
    g = _turns([(0, 1), (1, 2), (2, 4)])
    assert repair([0, 1, 2, 4], g, arcs(g), tt) == ([0, 1, 2, 4], 0)  # nothing to repair
    stuck = repair([0, 1, 2, 4], _turns([(0, 1)]), {(0, 1)}, tt)
    assert stuck.edges == [0, 1] and stuck.repairs == 1  # no way on: it ends there


@pytest.mark.slow
def test_the_loop_on_roads_drives_road_routes_with_sumos_information(tiny_run: Path) -> None:
    from cabbie.roads.job import run_match
    from cabbie.roads.matching import MatchConfig

    args = ["loop", "--run", str(tiny_run), "--network", "roads", "--router", "dijkstra",
            "--share", "50", "--seeds", "1", "--days", "1", "--window", "8-8.75"]  # fmt: skip
    if not (tiny_run / "roads" / "etm.npz").exists():
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2 and "cabbie match --run" in res.output
        run_match(tiny_run, MatchConfig())
    res = CliRunner().invoke(app, [*args[:-4], "--router", "td-oracle", "--window", "8-8.75"])
    assert res.exit_code == 2 and "hindsight" in res.output  # truth on roads: refused too
    assert (
        "--network nope: choose one of grid, roads"
        in CliRunner().invoke(app, [*args, "--network", "nope"]).output
    )
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    results = json.loads((tiny_run / "loop" / "roads" / "results.json").read_text())
    assert results["config"]["network"] == "roads" and results["simulated"] == 4
    rows = {r["strategy"]: r for r in results["rows"]}
    d, sumo = rows["dijkstra"], rows[SUMO]
    assert d["trips"] == sumo["trips"] > 100 and d["no_route"] == 0
    # Road routes driven as planned (the turns SUMO connects), on the same information as
    # SUMO's routing: nearly as fast as it (the corridor-free routes of a broken planner, with
    # a U-turn or a detour in most, took 25-50% longer here).
    assert d["as_planned"] > 0.8
    assert abs(d["mean_s"] - sumo["mean_s"]) < 0.1 * sumo["mean_s"]
    sims = sorted((tiny_run / "loop" / "roads" / "sims").glob("*dijkstra*.json"))
    record = json.loads(sims[0].read_text())
    assert record["planned"] + record["repaired"] >= d["trips"]  # planned again on the way
    by = d["by"]
    assert by["short"]["trips"] + by["long"]["trips"] == d["trips"]
    assert by["peak"]["trips"] == d["trips"] and by["off-peak"]["trips"] == 0  # 8-8.75 h
    assert by["short"]["saved_vs_sumo"]["n"] == by["short"]["trips"]
    # The tiny city has no 10-minute trips: long is the upper half by free-flow time.
    cut = next(iter(results["long_s"].values()))
    assert 0 < cut < 600 and abs(by["long"]["trips"] - d["trips"] / 2) <= 0.1 * d["trips"]
    page = (tiny_run / "report" / "loop-roads.md").read_text()
    assert f"at least {cut / 60:.1f} min" in page
    assert "Closed loop on roads" in page and "by trip length and departure" in page


@pytest.mark.slow
def test_the_road_planner_finds_what_sumos_fastest_path_finds(tiny_run: Path) -> None:
    from cabbie.maps import TrafficMaps
    from cabbie.roads.job import run_match
    from cabbie.roads.matching import MatchConfig
    from cabbie.routing.routers import CurrentDijkstra
    from cabbie.run import Run
    from cabbie.simulate.sumo.loop_roads import road_known, road_link, road_planner
    from cabbie.simulate.sumo.loop_routes import read_graph
    from cabbie.simulate.sumo.network import read_network

    run = Run(tiny_run)
    if not run.etm.exists():
        run_match(tiny_run, MatchConfig())
    net_file = tiny_run / "sumo" / "net" / "net.net.xml"
    net = read_network(net_file)
    g = read_graph(net_file, TrafficMaps.load(run.ttm).grid, net)
    known = road_known(run)
    link = road_link(known, net)
    plan = road_planner(known, CurrentDijkstra(), 7, link, g)
    rng = np.random.default_rng(1)
    tt = net.free_time * rng.uniform(1, 3, len(net.edges))  # a congested morning
    on = np.flatnonzero(link.road_of >= 0)
    o, d = rng.choice(on, 150), rng.choice(on, 150)
    o, d = o[o != d], d[o != d]
    routes = plan(0, tt, o, d, np.full(len(o), 8 * 3600.0))
    mine = np.array([tt[r.edges[1:]].sum() for r in routes if r is not None])
    pairs = list(zip(o.tolist(), d.tolist(), strict=True))
    best = np.array([tt[fastest_route(g, tt, a, b)[1:]].sum() for a, b in pairs])
    assert len(mine) == len(o)
    assert all(r is not None and r.edges[0] == a and r.edges[-1] == b
               for r, (a, b) in zip(routes, pairs, strict=True))  # fmt: skip
    # On the line graph of the turns SUMO connects it finds the edge graph's fastest routes
    # (the junction graph's, with a repair where SUMO has no turn, was within 1%), driven as
    # planned.
    assert (mine >= best - 1e-6).all() and mine.mean() < 1.01 * best.mean()
    assert all(r is not None and r.repairs == 0 for r in routes)


@pytest.mark.slow
def test_learned_road_routers_drive_in_the_loop_as_planned(tiny_run: Path) -> None:
    from cabbie.graph import line_graph
    from cabbie.roads.job import run_match
    from cabbie.roads.matching import MatchConfig
    from cabbie.run import Run
    from cabbie.simulate.sumo.loop_roads import road_known
    from cabbie.vin.edgetrain import EdgeSpec, train_edges

    run = Run(tiny_run)
    if not run.etm.exists():
        run_match(tiny_run, MatchConfig())
    # The road Known plans on the turns SUMO connects (the net's, recorded at simulation).
    known = road_known(run)
    assert known.roads is not None and known.roads.turns is not None
    every = line_graph(known.roads.u, known.roads.v)
    assert 0 < known.graph.n_edges < every.n_edges
    fc = ["forecast", "--run", str(tiny_run), "--network", "roads", "--model", "ha"]
    assert CliRunner().invoke(app, fc).exit_code == 0
    train_edges(run, EdgeSpec(kind="maxent", forecast="ha", epochs=1))
    train_edges(run, EdgeSpec(kind="vin", forecast="ha", epochs=1))
    args = ["loop", "--run", str(tiny_run), "--network", "roads", "--share", "50",
            "--seeds", "1", "--days", "1", "--window", "8-8.75"]  # fmt: skip
    res = CliRunner().invoke(app, [*args, "--router", "nope"])
    assert res.exit_code == 2 and "ha-vin" in res.output  # the trained models are named
    res = CliRunner().invoke(app, [*args, "--router", "maxent-irl,ha-vin"])
    assert res.exit_code == 0, res.output
    results = json.loads((tiny_run / "loop" / "roads" / "results.json").read_text())
    assert results["strategies"][-2:] == ["maxent-irl", "ha-vin"]
    rows = {r["strategy"]: r for r in results["rows"]}
    sumo = rows[SUMO]
    for name in ("maxent-irl", "ha-vin"):
        r = rows[name]
        assert r["trips"] == sumo["trips"] > 100 and r["no_route"] == 0
        # Every route driven as SUMO got it from the planner: no turn repaired.
        assert r["as_planned"] == 1.0 and r["repairs_per_route"] == 0.0
        assert abs(r["mean_s"] - sumo["mean_s"]) < 0.2 * sumo["mean_s"]
        sim = json.loads(
            next((tiny_run / "loop" / "roads" / "sims").glob(f"*-{name}-*")).read_text()
        )
        assert sim["planned"] >= r["trips"] and sim["repaired"] == 0
        assert r["by"]["short"]["trips"] + r["by"]["long"]["trips"] == r["trips"]
    assert "HA-VIN" in (tiny_run / "report" / "loop-roads.md").read_text()


def test_a_run_made_before_turns_gets_them_and_keeps_its_network(tiny_run: Path) -> None:
    from cabbie.roads.job import build_roads
    from cabbie.run import Run, made_with

    run = Run(tiny_run)
    edges = run.road_edges.read_bytes()
    turns = run.road_turns.read_bytes()
    run.road_turns.unlink()  # as `cabbie simulate sumo` wrote RUN/roads before turns
    net_file = tiny_run / "sumo" / "net" / "net.net.xml"
    res = CliRunner().invoke(app, ["roads", "--run", str(tiny_run), "--net", str(net_file),
                                   "--format", "sumo"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert run.road_edges.read_bytes() == edges  # the matching, maps and models stay valid
    assert run.road_turns.read_bytes() == turns
    assert made_with(run.road_turns) == made_with(run.road_edges)
    build_roads(tiny_run, net_file, "sumo")  # done: nothing is written again
    assert run.road_edges.read_bytes() == edges
