"""Forecasts of the edge maps (``cabbie forecast --network roads``): the grid's forecasters and
stage on RUN/roads/etm.npz, written to RUN/roads/forecast/.

A hand-made OSM street grid with synthetic edge maps tests the stage in seconds; a tiny SUMO
spider runs it on matched GPS against SUMO's true edge maps (slow; needs the ``sumo`` extra).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.forecast.job import ForecastStage, run_forecast
from cabbie.forecast.models import Baseline
from cabbie.forecast.neural import NeuralForecaster
from cabbie.forecast.registry import load_forecaster
from cabbie.forecast.settings import ForecastSettings, ForecastSpec
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.roads.network import read_network, write_network
from cabbie.roads.readers import read_osm
from cabbie.run import Run
from cabbie.stages import is_done
from roadcity import osm_grid, tiny_sumo

DAYS, SLOTS = 10, 3
FAST = ForecastSettings(preset="fast", epochs=3, folds=0)


@pytest.fixture
def road_run(tmp_path: Path) -> Path:
    """A run holding a 4 x 4 street grid (48 edges) and 10 days of edge maps that grow 5% a day
    around each edge's free-flow time, with blanks."""
    osm = tmp_path / "city.osm"
    osm_grid(osm)
    net = read_osm(osm)
    run = Run(tmp_path / "run")
    run.roads_dir.mkdir(parents=True)
    write_network(net, run.road_nodes, run.road_edges, fingerprint="test")
    rng = np.random.default_rng(0)
    growth = 1.05 ** np.arange(DAYS)[:, None, None]
    etm = net.free_time[None, None] * growth * rng.lognormal(0, 0.05, (DAYS, SLOTS, net.n_edges))
    etm[rng.random(etm.shape) < 0.2] = np.nan
    EdgeMaps(
        etm=etm.astype(np.float32),
        count=np.isfinite(etm).astype(np.int32),
        day=np.datetime64("2026-03-02") + np.arange(DAYS).astype("timedelta64[D]"),
        slot_start=8 * 3600 + 1200 * np.arange(SLOTS),
        slot_s=1200,
        tz="Asia/Shanghai",
        edge_id=net.edge_id,
        stat="mean",
    ).save(run.etm)
    return run.root


def test_an_edge_forecast_has_the_grid_forecasts_arrays_and_resumes(road_run: Path) -> None:
    run = Run(road_run)
    spec = ForecastSpec("ha", ForecastSettings(folds=2), network="roads")
    m = run_forecast(run, spec)
    z = np.load(run.forecast_npz("ha", "roads"))
    etm = EdgeMaps.load(run.etm).etm
    assert {"pred", "role", "fold"} <= set(z.files) and z["pred"].shape == etm.shape
    roles = z["role"].tolist()
    assert roles[:4] == ["history"] * 4 and roles[-3:] == ["test"] * 3
    assert np.isnan(z["pred"][:4]).all() and np.isfinite(z["pred"][4:]).all()
    assert set(z["fold"][4:7]) == {0, 1} and (z["fold"][-3:] == 2).all()
    test = [i for i, r in enumerate(roles) if r == "test"]
    fit = [i for i, r in enumerate(roles) if r == "fit"]
    ha = Baseline("ha").fit(etm, fit, []).predict(etm, test)
    np.testing.assert_allclose(z["pred"][test], ha, rtol=1e-6)  # the one HA, on edges
    assert m["vs_gps"]["all"]["n"] == int(np.isfinite(etm[test]).sum())
    out = run.forecast_dir("ha", "roads")
    assert {"fig6.png", "roadmap.png", "metrics.json", "stage.json"} <= {
        p.name for p in out.iterdir()
    }
    assert not run.forecast_root.exists()  # the grid's forecasts are not touched
    stage = ForecastStage.of(run, spec)
    assert is_done(stage) and ForecastStage.of(run, ForecastSpec("ha")).out == run.forecast_dir(
        "ha"
    )
    res = CliRunner().invoke(
        app,
        ["forecast", "--run", str(road_run), "--network", "roads", "--model", "ha", "--folds", "2"],
    )
    assert res.exit_code == 0, res.output
    assert is_done(stage) and "RUN/roads/forecast" not in res.output
    assert str(run.road_forecast_root) in res.output.replace("\n", "")
    table = (run.road_forecast_root / "table.md").read_text()
    assert "edge traverse-time map (roads)" in table and "| ha | gps |" in table


def test_lstm_and_the_graph_forecaster_run_on_edges_and_load_back(road_run: Path) -> None:
    run = Run(road_run)
    for name in ("last", "ha", "lstm", "dcrnn"):
        run_forecast(run, ForecastSpec(name, FAST, network="roads"))
    back = load_forecaster(run.forecast_dir("dcrnn", "roads"))  # its links saved with it
    net = read_network(run.road_nodes, run.road_edges)
    assert isinstance(back, NeuralForecaster) and back.adjacency is not None
    assert np.array_equal(back.adjacency, net.edge_links())
    etm = EdgeMaps.load(run.etm).etm
    z = np.load(run.forecast_npz("dcrnn", "roads"))
    test = list(np.flatnonzero(z["role"] == "test"))
    np.testing.assert_allclose(back.predict(etm, test), z["pred"][test], rtol=1e-5)
    table = (run.road_forecast_root / "table.md").read_text()
    assert "| dcrnn |" in table and "| lstm |" in table and "Against ha" in table
    run_forecast(run, ForecastSpec("last", ForecastSettings(folds=0, horizon=2), network="roads"))
    h2 = np.load(run.forecast_npz("last-h2", "roads"))["pred"]
    seen = np.isfinite(etm[test, 0])
    assert np.array_equal(h2[test, 2][seen], etm[test, 0][seen])  # 2 slots ahead: slot s - 2
    assert "last-h2" in (run.road_forecast_root / "table.md").read_text()


def test_a_forecaster_of_the_other_network_or_no_edge_maps_is_one_line(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(
        app, ["forecast", "--run", str(tmp_path), "--network", "roads", "--model", "convlstm"]
    )
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1
    assert "needs a grid" in res.output
    res = runner.invoke(app, ["forecast", "--run", str(tmp_path), "--network", "roads"])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1
    assert "etm.npz: missing; run `cabbie match" in res.output
    res = runner.invoke(app, ["forecast", "--run", str(tmp_path), "--network", "rails"])
    assert res.exit_code == 2 and "choose one of grid, roads" in res.output


@pytest.mark.slow
def test_a_sumo_citys_matched_edge_maps_are_forecast_and_scored_on_its_truth(
    tmp_path: Path,
) -> None:
    pytest.importorskip("libsumo")
    from cabbie.roads import job
    from cabbie.roads.matching import MatchConfig
    from cabbie.simulate.sumo import scenario

    run = tmp_path / "run"
    scenario.simulate_sumo(tiny_sumo(days=7), run, say=lambda m: None)  # type: ignore[arg-type]
    job.run_match(run, MatchConfig())
    res = CliRunner().invoke(
        app,
        [
            *("forecast", "--run", str(run), "--network", "roads", "--model", "ha,lstm"),
            *("--m", "1", "--preset", "fast", "--epochs", "3"),
        ],
    )
    assert res.exit_code == 0, res.output
    m = Run(run)
    for name in ("ha", "lstm"):
        metrics = load_forecaster(m.forecast_dir(name, "roads")).state()
        assert metrics["name"] == name
    z = np.load(m.forecast_npz("lstm", "roads"))
    truth = EdgeMaps.load(m.truth_etm)
    assert z["pred"].shape == truth.etm.shape
    table = (m.road_forecast_root / "table.md").read_text()
    assert "| lstm | truth |" in table  # scored on SUMO's true edge maps too
    assert re.search(r"\| lstm \| [01]\.\d{3} \[[01]\.\d{3}, [0-9.]+\] \|", table)  # vs HA
