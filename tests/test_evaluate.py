"""The evaluation harness end to end on a small built-in city (and the vehicle split)."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.errors import CabbieError
from cabbie.evaluation.job import evaluate, evaluate_done
from cabbie.evaluation.kinds import method_kind, recommended
from cabbie.evaluation.report import (
    ANSWER_ROWS,
    COLUMNS,
    DIST_COLUMNS,
    MAIN_ROWS,
    ROUTES_SCHEMA,
    pct,
)
from cabbie.forecast.job import run_forecast
from cabbie.grid import direction_of
from cabbie.known import BLOCKED_MOVES, Known, current_maps
from cabbie.maps import TYPICAL_S, TrafficMaps
from cabbie.pipeline import run_pipeline
from cabbie.presets import PIPELINES, PipelineConfig
from cabbie.routing.labels import label
from cabbie.routing.routers import COMPILED, ROUTERS, Queries, States
from cabbie.run import Run, RunError
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.timezone import seconds_of_day
from cabbie.vin.demos import load_vin_data
from cabbie.vin.train import load_vin, train

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval")
    simulate_city(CityConfig(days=11, trips_per_day=250, grid_size=(10, 10)), out, report=False)
    run_forecast(out, "ha", folds=2)
    return out


@pytest.fixture(scope="module")
def evaluated(city: Path) -> dict:  # type: ignore[type-arg]
    for seed in (0, 1):
        train(city, "simple", forecast="ha", preset="demo", epochs=1, seed=seed, score_routes=False)
    train(city, "double", forecast="ha", preset="demo", epochs=1, score_routes=False)
    res = CliRunner().invoke(app, ["evaluate", "--run", str(city)])
    assert res.exit_code == 0, res.output
    assert "Table IV" in res.output and "report.html" in res.output
    return json.loads((city / "report" / "results.json").read_text())  # type: ignore[no-any-return]


def test_every_router_is_scored_with_seeds_and_bootstrap(evaluated: dict) -> None:  # type: ignore[type-arg]
    m = evaluated["methods"]
    assert list(m) == [
        "td-oracle",
        "driver",
        "driver-true",
        "dijkstra",
        "dijkstra-true-map",
        "dijkstra-true-last",
        "ha-vin",
        "simple-vin",
    ]
    assert m["simple-vin"]["seeds"] == 2 and m["simple-vin"]["models"] == [
        "simple-vin",
        "simple-vin-s1",
    ]
    assert m["simple-vin"]["all"]["top1"]["n"] == 2 and np.isfinite(
        m["simple-vin"]["all"]["top1"]["std"]
    )
    assert evaluated["reference"] == "ha-vin"
    assert set(evaluated["bootstrap"]) == set(m) - {"ha-vin"}
    # The oracle plans on the scoring maps themselves: it always arrives, and beats the
    # experienced (but noisy, anticipating) drivers on their own trips.
    assert m["td-oracle"]["all"]["success"]["mean"] == 1
    assert m["td-oracle"]["all"]["td_saved"]["mean"] > 0
    assert m["driver"]["all"]["regret"]["mean"] > 0
    for name, v in m.items():
        # the oracle is the fastest route on the scoring maps (up to slot-boundary effects)
        assert v["all"]["regret"]["mean"] >= -0.005, name
        for period in ("peak", "offpeak"):
            assert v[period]["cases"]["mean"] > 0
        assert v["peak"]["cases"]["mean"] + v["offpeak"]["cases"]["mean"] == evaluated["cases"]
    # Dijkstra finds a path on the filled maps for every case; the VINs nearly always arrive.
    assert m["dijkstra"]["all"]["reached"]["mean"] == 1
    assert m["simple-vin"]["all"]["reached"]["mean"] > 0.9
    assert m["ha-vin"]["all"]["reached"]["mean"] > 0.9
    # A route through a move the truth blocks fails: Dijkstra on the GPS map cuts across
    # blocked cells (their filled entries are optimistic); the oracle and the true path never.
    assert evaluated["blocked_rule"] == "truth"
    assert m["dijkstra"]["all"]["blocked"]["mean"] > 0.05
    for name, v in m.items():
        for period in ("all", "peak", "offpeak"):
            p = v[period]
            assert p["success"]["mean"] + p["blocked"]["mean"] == pytest.approx(
                p["reached"]["mean"]
            ), name
    for name in ("td-oracle", "driver-true", "dijkstra-true-map"):
        assert m[name]["all"]["blocked"]["mean"] == 0 and m[name]["all"]["success"]["mean"] == 1
        assert m[name]["all"]["revisit"]["mean"] == 0 and m[name]["fallback_share"] == 0
    # The last slot's true map knows where the truth blocks: fewer blocked moves and less
    # regret than on the last slot's GPS map, more regret than on the departure slot's truth.
    last, gps, dep = (m[k]["all"] for k in ("dijkstra-true-last", "dijkstra", "dijkstra-true-map"))
    assert last["blocked"]["mean"] < gps["blocked"]["mean"]
    assert dep["regret"]["mean"] <= last["regret"]["mean"] < gps["regret"]["mean"]
    # The drivers' true paths: every test trip maps to one, and they are no slower than the
    # GPS-matched routes (which cut corners a real car cannot).
    assert evaluated["true_paths"] == {"mapped": evaluated["cases"], "unmapped": 0}
    assert m["driver-true"]["label"] == "Driver (true path)"
    assert m["driver-true"]["all"]["regret"]["mean"] <= m["driver"]["all"]["regret"]["mean"]
    for v in m.values():  # the distribution is ordered
        a = v["all"]
        assert a["regret_median"]["mean"] <= a["regret_p90"]["mean"] <= a["regret_p99"]["mean"]
    # Actions are ranked by the methods that rank them (VIN: Q, Dijkstra: time to go) ...
    for name in ("dijkstra", "dijkstra-true-map", "ha-vin", "simple-vin"):
        top1, top2 = m[name]["all"]["top1"]["mean"], m[name]["all"]["top2"]["mean"]
        assert 0.2 < top1 < top2 < 1, name
    # ... and not by those that do not.
    assert m["driver"]["all"]["top1"]["n"] == 0 and m["td-oracle"]["all"]["top1"]["n"] == 0
    assert evaluated["truth"] and evaluated["cases"] == m["driver"]["all"]["cases"]["mean"]


def test_dijkstra_on_the_true_last_slot_map_keeps_blocked_moves_blocked(
    city: Path,
    evaluated: dict,  # type: ignore[type-arg]
) -> None:
    """Only a departure in slot 0 (no last slot: the map there is filled as the GPS maps are)
    may take a move the truth blocks."""
    maps = TrafficMaps.load(Run(city).ttm)
    routes = pq.read_table(city / "report" / "routes.parquet").to_pylist()
    mine = [r for r in routes if r["method"] == "dijkstra-true-last"]
    assert len(mine) == evaluated["cases"] and any(r["blocked"] for r in mine)
    blocked_t = np.array([r["depart_utc"].timestamp() for r in mine if r["blocked"]])
    slots = (seconds_of_day(blocked_t, maps.tz) - maps.slot_start[0]) // maps.slot_s
    assert set(slots.astype(int).tolist()) == {0}


def _md_row(md: str, label: str) -> list[str]:
    rows = [line for line in md.splitlines() if line.startswith(f"| {label} |")]
    assert len(rows) >= 1, label
    return [cell.strip() for cell in rows[0].strip("|").split("|")]


def test_report_tables_show_the_numbers_of_results_json(city: Path, evaluated: dict) -> None:  # type: ignore[type-arg]
    md = (city / "report" / "report.md").read_text()
    # The answer first: the recommended router beside the paper's methods, Dijkstra among them.
    best = recommended(evaluated)
    assert best is not None and method_kind(best, evaluated["methods"][best]) == "deployable"
    answer = md.split("## The answer: ")[1].split("## The details")[0]
    assert answer.startswith(evaluated["methods"][best]["label"])
    assert md.index("## The answer") < md.index("## Table IV")
    labels = [line.split("|")[1].strip() for line in answer.splitlines() if line.startswith("| ")]
    want = [label(m) for m in dict.fromkeys([best, *ANSWER_ROWS]) if m in MAIN_ROWS or m == best]
    want += [label(m) for m in ("maxent-irl",) if m in evaluated["methods"] and m != best]
    assert labels[1:] == [f"{want[0]} (recommended)", *want[1:]]  # after the header
    row = _md_row(answer, f"{want[0]} (recommended)")
    a = evaluated["methods"][best]["all"]
    assert row[1:4] == [pct(a["success"]), pct(a["regret"]), pct(a["regret_p90"], std=False)]
    table4 = md.split("## Table IV")[1]
    for method in MAIN_ROWS:
        row = _md_row(table4, label(method))
        m, paper = evaluated["methods"].get(method), evaluated["paper"][method]
        assert row[1] == str(m["seeds"] if m else 0)
        for i, k in enumerate(("top1", "top2", "success", "saved")):
            assert row[2 + 2 * i] == (pct(m["all"][k]) if m else "not run"), (method, k)
            assert row[3 + 2 * i] == ("-" if paper[k] is None else f"{paper[k]:.1f}%")
    every = md.split("## Every method")[1]  # the extended table of all trips: every method
    kinds = {"td-oracle": "hindsight", "driver": "drivers' record", "dijkstra": "deployable"}
    for method, m in evaluated["methods"].items():
        row = _md_row(every, m["label"])
        assert row[1] == kinds.get(method, row[1])
        assert row[3] == f"{int(m['all']['cases']['mean']):,}"
        assert row[4:10] == [pct(m["all"][k]) for k in COLUMNS]
    # Hindsight methods and the drivers' records come after every deployable router.
    rows = [line for line in every.split("peak departures:")[0].splitlines() if line[:2] == "| "]
    shown = [r.split("|")[2].strip() for r in rows[1:]]  # below the header
    assert len(shown) == len(evaluated["methods"]) and "hindsight" in shown
    assert shown == sorted(shown, key=["deployable", "hindsight", "drivers' record"].index)
    dist = md.split("## How the routes are distributed")[1]  # all trips first
    for m in evaluated["methods"].values():
        row = _md_row(dist, m["label"])
        assert row[2] == str(m["seeds"])
        assert row[3:] == [pct(m["all"][k], std=False) for k in DIST_COLUMNS], m["label"]
    page = (city / "report" / "report.html").read_text()
    assert page.count("<table>") >= 8 and "Simple-VIN" in page
    assert "How the routes are distributed" in page and "Driver (true path)" in page
    for f in evaluated["figures"]:
        assert (city / "report" / f).stat().st_size > 1000, f


def test_routes_parquet_holds_every_route_of_every_router(city: Path, evaluated: dict) -> None:  # type: ignore[type-arg]
    t = pq.read_table(city / "report" / "routes.parquet")
    assert t.schema == ROUTES_SCHEMA
    n = evaluated["cases"]
    m = evaluated["methods"]
    models = [(k, k) for k in m if k not in ("simple-vin", "ha-vin")]
    models += [("ha-vin", "ha-vin"), ("simple-vin", "simple-vin"), ("simple-vin", "simple-vin-s1")]
    counts = t.group_by(["method", "model"]).aggregate([("trip_id", "count")]).to_pylist()
    assert {(r["method"], r["model"]): r["trip_id_count"] for r in counts} == dict.fromkeys(
        models, n
    )
    rows = t.to_pydict()
    success, blocked = np.array(rows["success"]), np.array(rows["blocked"])
    td, regret = np.array(rows["td_seconds"]), np.array(rows["regret"])
    assert np.array_equal(np.isfinite(td), success) and not (success & blocked).any()
    assert np.isnan(regret[~success]).all()
    method, model = np.array(rows["method"]), np.array(rows["model"])
    assert np.allclose(regret[(method == "td-oracle") & success], 0)
    # Per model, the rows agree with results.json's per-seed numbers.
    for k, v in m.items():
        for seed, name in enumerate(dict.fromkeys(model[method == k].tolist())):
            sel = model == name
            assert success[sel].mean() == pytest.approx(v["per_seed"][seed]["all"]["success"])
            assert blocked[sel].mean() == pytest.approx(v["per_seed"][seed]["all"]["blocked"])
            assert np.nanmean(regret[sel]) == pytest.approx(v["per_seed"][seed]["all"]["regret"])
    # The cells are the routes: 8-connected steps from the trip's origin, at its departure.
    trips = pq.read_table(city / "trips.parquet").to_pydict()
    at = {tid: i for i, tid in enumerate(trips["trip_id"])}
    cols = TrafficMaps.load(city / "ttm.npz").grid.cols
    for i in range(0, t.num_rows, 97):
        j, cells = at[rows["trip_id"][i]], np.array(rows["cells"][i])
        if not len(cells):  # no route at all (a failure)
            assert not success[i]
            continue
        assert divmod(int(cells[0]), cols) == (trips["origin_row"][j], trips["origin_col"][j])
        assert rows["day"][i] == trips["day"][j] and rows["depart_utc"][i] == trips["start"][j]
        steps = np.abs(np.diff(np.stack(np.divmod(cells, cols)), axis=1))
        assert steps.max(initial=1) <= 1 and (steps.sum(axis=0) > 0).all()
        if success[i]:
            assert divmod(int(cells[-1]), cols) == (trips["dest_row"][j], trips["dest_col"][j])


def test_evaluate_records_a_fingerprint(city: Path, evaluated: dict) -> None:  # type: ignore[type-arg]
    assert evaluate_done(city)
    assert not evaluate_done(city, max_cases=10)


@dataclass(frozen=True)
class StraightLine:
    """The docs/architecture.md example: head straight for the destination, ignoring traffic."""

    method: str = "straight"
    name: str = "straight"
    uses_truth: bool = False  # True if it reads the truth or the scored trips
    plans: str = COMPILED

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        g, routes = known.grid, []
        for o, d in zip(queries.origin, queries.dest, strict=True):
            (r, c), (dr, dc) = g.cell(o), g.cell(d)
            path = [int(o)]
            while (r, c) != (dr, dc):
                r, c = r + np.sign(dr - r), c + np.sign(dc - c)
                path.append(int(g.node(r, c)))
            routes.append(np.array(path))
        return routes

    def rank(self, states: States, known: Known, k: int) -> np.ndarray:
        dr, dc = known.grid.cell(states.dest)
        first = direction_of(np.sign(dr - states.row), np.sign(dc - states.col))
        return np.stack([(first + i) % 8 for i in range(k)], axis=1)  # then clockwise


def test_add_a_router_as_the_architecture_notes_say(
    city: Path,
    evaluated: dict,  # type: ignore[type-arg]
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    run = tmp_path / "run"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("report"))
    monkeypatch.setitem(ROUTERS, "straight", lambda s: [StraightLine()])
    r = evaluate(run, max_cases=40)
    s = r["methods"]["straight"]
    assert list(r["methods"])[-1] == "straight" and s["seeds"] == 1
    assert s["all"]["cases"]["mean"] == r["cases"] == 40
    assert s["all"]["reached"]["mean"] == 1  # a straight line is never longer than the cap
    assert (
        "straight" in r["bootstrap"]
        and "| straight |" in (run / "report" / "report.md").read_text()
    )
    # Its top-1 is the share of test moves that head straight for the destination.
    _, demos, _, _, _ = load_vin_data(Run(run), None)
    test = demos.of_role("test")
    dr, dc = TrafficMaps.load(run / "ttm.npz").grid.cell(demos.dest[test])
    straight = direction_of(np.sign(dr - demos.row[test]), np.sign(dc - demos.col[test]))
    assert s["all"]["top1"]["mean"] == pytest.approx(np.mean(straight == demos.action[test]))


def test_evaluate_without_models_says_what_to_do(city: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("vin", "report"))
    res = CliRunner().invoke(app, ["evaluate", "--run", str(run)])
    assert res.exit_code == 2 and "cabbie train" in res.output


def test_vehicle_split_keeps_test_taxis_out_of_the_maps(
    city: Path,
    evaluated: dict,  # type: ignore[type-arg]  # trains the days-split VIN copied below
    tmp_path: Path,
) -> None:
    run = tmp_path / "veh"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("vin", "report", "forecast"))
    _, demos, roles, known, _ = load_vin_data(Run(run), None, split="vehicles")
    assert set(np.unique(demos.role)) == {"fit", "val", "test"}
    share = np.mean(roles.trip == "test")
    assert 0.1 < share < 0.3
    full = TrafficMaps.load(run / "ttm.npz").ttm
    assert np.isfinite(known.current_raw).sum() < np.isfinite(full).sum()
    train(run, "simple", split="vehicles", preset="demo", epochs=1, score_routes=False)
    train(
        run, "double", forecast="ha", split="vehicles", preset="demo", epochs=1, score_routes=False
    )
    res = CliRunner().invoke(app, ["evaluate", "--run", str(run)])
    assert res.exit_code == 0, res.output
    r = json.loads((run / "report" / "results.json").read_text())
    assert (
        r["split"] == "vehicles"
        and "ha-vin" in r["methods"]
        and "test taxis" in (run / "report" / "report.md").read_text()
    )
    shutil.copytree(city / "vin" / "simple-vin", run / "vin" / "days-vin")  # trained on days
    res = CliRunner().invoke(app, ["evaluate", "--run", str(run)])
    assert res.exit_code == 2 and "different splits" in res.output


def test_pipeline_runs_every_stage_then_resumes(tmp_path: Path) -> None:
    cfg = PipelineConfig(
        forecasts=("ha",),
        vins=("simple-vin", "ha-vin-cost"),
        seeds=1,
        days=11,
        trips_per_day=200,
        grid=(10, 10),
        vin_epochs=1,
        maxent_epochs=1,
    )
    said: list[str] = []
    results = run_pipeline(tmp_path, cfg, say=said.append)
    assert {"simple-vin", "ha-vin-cost", "maxent-irl", "dijkstra", "td-oracle"} <= set(
        results["methods"]
    )
    assert (tmp_path / "report" / "report.html").exists()
    assert not any("done before" in s for s in said)
    said.clear()
    run_pipeline(tmp_path, cfg, say=said.append)
    # city, forecast, two VINs, MaxEnt IRL, evaluate
    assert sum("done before" in s for s in said) == 6


def test_the_real_data_pipeline_runs_on_an_ingested_run_and_refuses_anything_else(
    city: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("vin", "report", "forecast"))
    cfg = replace(
        PIPELINES["real"],
        forecasts=("ha",),
        vins=("ha-vin-cost",),
        seeds=1,
        learned_seeds=1,
        vin_epochs=1,
        maxent=False,
    )
    said: list[str] = []
    results = run_pipeline(run, cfg, say=said.append)
    assert not any("city" in s for s in said)  # nothing simulated: the run's own maps are used
    assert {"ha-vin-cost", "dijkstra", "td-oracle"} <= set(results["methods"])
    res = CliRunner().invoke(app, ["experiment", "--run", str(tmp_path / "nothing-here")])
    assert res.exit_code == 2 and "manifest" in res.output.lower()
    res = CliRunner().invoke(app, ["experiment", "--run", str(run), "--preset", "quick"])
    assert res.exit_code == 2 and "--preset 'quick'" in res.output and "fast, real" in res.output


def test_information_ceilings_see_other_current_maps(city: Path, tmp_path: Path) -> None:
    """``--current own|true|own-true``: the VIN is given the departure slot's own GPS map, the
    last slot's true map (blocked moves expensive) or the departure slot's true map, named and
    labelled as such and scored with the rest; ``last`` stays the last complete slot's GPS
    map."""
    run = tmp_path / "run"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("vin", "report"))
    r = Run(run)
    maps = TrafficMaps.load(r.ttm)
    last, own = current_maps(r, maps, "last"), current_maps(r, maps, "own")
    np.testing.assert_array_equal(last[:, 1:], maps.ttm[:, :-1])
    assert np.isnan(last[:, 0]).all()
    np.testing.assert_array_equal(own, maps.ttm)
    true = current_maps(r, maps, "true")
    truth = TrafficMaps.load(r.truth_ttm).on_days(maps.day)[:, :-1]
    seen = np.isfinite(truth)
    np.testing.assert_array_equal(true[:, 1:][seen], truth[seen])
    assert (~seen).any() and (true[:, 1:][~seen] == BLOCKED_MOVES * TYPICAL_S).all()
    # own-true: the departure slot's own true map (what the drivers see), blocked the same way
    np.testing.assert_array_equal(current_maps(r, maps, "own-true")[:, :-1], true[:, 1:])
    for current in ("own", "true"):
        train(run, "simple", preset="demo", epochs=0, planner="soft", current=current)
    assert sorted(p.name for p in (run / "vin").iterdir()) == [
        "simple-vin-soft-now-own",
        "simple-vin-soft-now-true",
    ]
    res = evaluate(run, max_cases=40)["methods"]
    assert res["simple-vin-soft-now-true"]["label"] == (
        "Simple-VIN (soft planner, true last-slot map as current map)"
    )
    # The untrained soft planner is Dijkstra on its current map: with the true one it avoids
    # the moves the truth blocks, which the GPS map's Dijkstra does not.
    assert (
        res["simple-vin-soft-now-true"]["all"]["blocked"]["mean"]
        < (res["dijkstra"]["all"]["blocked"]["mean"])
    )
    with pytest.raises(CabbieError, match="--current"):
        train(run, "simple", preset="demo", epochs=0, current="tomorrow")
    # A soft model of an older cost form is refused, by name, not silently re-read.
    model_dir = run / "vin" / "simple-vin-soft-now-own"
    config = json.loads((model_dir / "config.json").read_text())
    del config["soft_z_down"]
    (model_dir / "config.json").write_text(json.dumps(config))
    with pytest.raises(RunError, match=re.escape(f"{model_dir}: a soft-planner model of an older")):
        load_vin(model_dir)


def test_the_pipeline_runs_steps_side_by_side_after_what_they_need(tmp_path: Path) -> None:
    """workers=2: each forecast and training in a one-thread process, a VIN only once its
    forecast is done; the same models as the serial run on one torch thread; then resumes."""
    cfg = PipelineConfig(
        forecasts=("ha",),
        vins=("simple-vin", "ha-vin-soft"),
        days=11,
        trips_per_day=200,
        grid=(10, 10),
        vin_epochs=1,
        maxent_epochs=1,
        workers=2,
    )
    said: list[str] = []
    results = run_pipeline(tmp_path / "side", cfg, say=said.append)
    assert {"simple-vin", "ha-vin-soft", "maxent-irl", "dijkstra"} <= set(results["methods"])
    ended = next(i for i, s in enumerate(said) if re.match(r"forecast ha: \d+ s", s))
    assert ended < said.index("train ha-vin-soft: started"), said
    assert sum("started" in s for s in said) == 4  # forecast, two VINs, MaxEnt IRL
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        serial = run_pipeline(tmp_path / "serial", replace(cfg, workers=1), say=lambda _: None)
    finally:
        torch.set_num_threads(before)
    for method in ("simple-vin", "ha-vin-soft", "maxent-irl"):
        assert serial["methods"][method]["all"] == results["methods"][method]["all"], method
    said.clear()
    run_pipeline(tmp_path / "side", cfg, say=said.append)
    assert sum("done before" in s for s in said) == 6 and not any("started" in s for s in said)
