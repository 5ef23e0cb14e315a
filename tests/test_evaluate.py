"""The evaluation harness end to end on a small built-in city (and the vehicle split)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cabbie.cli import app

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cabbie.forecast.job import run_forecast
    from cabbie.simulate.city import CityConfig
    from cabbie.simulate.scenario import simulate_city

    out = tmp_path_factory.mktemp("eval")
    simulate_city(CityConfig(days=11, trips_per_day=250, grid_size=(10, 10)), out, report=False)
    run_forecast(out, "ha", folds=2)
    return out


@pytest.fixture(scope="module")
def evaluated(city: Path) -> dict:  # type: ignore[type-arg]
    from cabbie.vin.train import train

    for seed in (0, 1):
        train(city, "simple", forecast="ha", preset="demo", epochs=1, seed=seed, score_routes=False)
    train(city, "double", forecast="ha", preset="demo", epochs=1, score_routes=False)
    res = CliRunner().invoke(app, ["evaluate", "--run", str(city)])
    assert res.exit_code == 0, res.output
    assert "Table IV" in res.output and "report.html" in res.output
    return json.loads((city / "report" / "results.json").read_text())  # type: ignore[no-any-return]


def test_every_router_is_scored_with_seeds_and_bootstrap(evaluated: dict) -> None:  # type: ignore[type-arg]
    m = evaluated["methods"]
    assert set(m) == {
        "td-oracle",
        "driver",
        "dijkstra",
        "dijkstra-true-map",
        "simple-vin",
        "ha-vin",
    }
    assert m["simple-vin"]["seeds"] == 2 and m["simple-vin"]["models"] == [
        "simple-vin",
        "simple-vin-s1",
    ]
    assert m["simple-vin"]["all"]["top1"]["n"] == 2 and np.isfinite(
        m["simple-vin"]["all"]["top1"]["std"]
    )
    assert evaluated["reference"] == "ha-vin"
    assert set(evaluated["bootstrap"]) == set(m) - {"ha-vin"}
    assert (
        m["td-oracle"]["all"]["regret"]["mean"] == 0
        and m["td-oracle"]["all"]["success"]["mean"] == 1
    )
    assert m["driver"]["all"]["td_saved"]["mean"] == 0
    for name, v in m.items():
        # the oracle is the fastest route on the scoring maps (up to slot-boundary effects)
        assert v["all"]["regret"]["mean"] >= -0.005, name
        assert 0 <= v["all"]["success"]["mean"] <= 1
        for period in ("peak", "offpeak"):
            assert v[period]["cases"]["mean"] > 0
    assert 0 < m["dijkstra"]["all"]["top1"]["mean"] <= m["dijkstra"]["all"]["top2"]["mean"] <= 1
    assert evaluated["truth"] and evaluated["cases"] == m["driver"]["all"]["cases"]["mean"]


def test_report_has_the_papers_table_and_figures(city: Path, evaluated: dict) -> None:  # type: ignore[type-arg]
    md = (city / "report" / "report.md").read_text()
    assert "| LSTM-VIN | 0 | not run | 50.9% |" in md and "| GS-VIN |" in md
    assert "| Simple-VIN | 2 |" in md and "Table II" in md and "paired bootstrap" in md
    page = (city / "report" / "report.html").read_text()
    assert page.count("<table>") >= 5 and "Simple-VIN" in page
    for f in evaluated["figures"]:
        assert (city / "report" / f).stat().st_size > 1000, f


def test_evaluate_without_models_says_what_to_do(city: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("vin", "report"))
    res = CliRunner().invoke(app, ["evaluate", "--run", str(run)])
    assert res.exit_code == 2 and "cabbie train" in res.output


def test_vehicle_split_keeps_test_taxis_out_of_the_maps(city: Path, tmp_path: Path) -> None:
    from cabbie.vin.train import load_triads, train

    run = tmp_path / "veh"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("vin", "report", "forecast"))
    t = load_triads(run, None, split="vehicles")
    assert set(np.unique(t.demo_role)) == {"fit", "val", "test"}
    share = np.mean(t.trip_role == "test")
    assert 0.1 < share < 0.3
    assert t.current is not None
    from cabbie.maps import TrafficMaps

    full = TrafficMaps.load(run / "ttm.npz").ttm
    assert np.isfinite(t.current).sum() < np.isfinite(full).sum()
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
    from cabbie.pipeline import PipelineConfig, run_pipeline

    cfg = PipelineConfig(
        forecasts=("ha",),
        vins=(("simple", "ha"), ("double", "ha")),
        seeds=1,
        days=11,
        trips_per_day=200,
        grid=(10, 10),
        vin_epochs=1,
    )
    said: list[str] = []
    results = run_pipeline(tmp_path, cfg, say=said.append)
    assert {"simple-vin", "ha-vin", "dijkstra", "td-oracle"} <= set(results["methods"])
    assert (tmp_path / "report" / "report.html").exists()
    assert not any("done before" in s for s in said)
    said.clear()
    run_pipeline(tmp_path, cfg, say=said.append)
    assert sum("done before" in s for s in said) == 4  # city, forecast, two VINs
