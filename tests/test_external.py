"""``cabbie evaluate --test-input``: RUN's models scored on other vehicles' trips, RUN untouched."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.evaluation.external import external_name
from cabbie.forecast.job import run_forecast
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.vin.train import train


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("external")
    simulate_city(CityConfig(days=11, trips_per_day=250, grid_size=(10, 10)), out, report=False)
    run_forecast(out, "ha", folds=2)
    train(out, "simple", forecast="ha", preset="demo", epochs=1, score_routes=False)
    res = CliRunner().invoke(app, ["evaluate", "--run", str(out)])
    assert res.exit_code == 0, res.output
    return out


def _cli(*args: object) -> Any:
    return CliRunner().invoke(app, [str(a) for a in args])


def _digest(paths: list[Path]) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def _routes(path: Path) -> dict[tuple[Any, ...], float]:
    t = pq.read_table(path).to_pylist()
    return {(r["method"], r["model"], r["depart_utc"], r["cells"][0]): r["td_seconds"] for r in t}


def test_the_runs_own_fixes_as_external_input_give_the_runs_own_results(city: Path) -> None:
    protected = [city / "ttm.npz", city / "report" / "results.json", city / "trips.parquet"]
    before = _digest(protected)
    res = _cli("evaluate", "--run", city, "--test-input", city / "input" / "fixes.parquet")
    assert res.exit_code == 0, res.output
    ext = city / "external" / "fixes"
    assert (ext / "report" / "report.html").exists() and "external" in res.output
    own = json.loads((city / "report" / "results.json").read_text())
    got = json.loads((ext / "report" / "results.json").read_text())
    assert got["cases"] == own["cases"] > 50
    assert got["external"]["on_test_days"] >= got["cases"]
    for method, m in own["methods"].items():
        for key in ("success", "regret", "top1", "td_saved"):
            assert got["methods"][method]["all"][key] == m["all"][key], (method, key)
    assert _digest(protected) == before  # RUN's maps, report and trips are only read


def test_half_the_vehicles_are_planned_on_the_runs_maps(city: Path, tmp_path: Path) -> None:
    fixes = pq.read_table(city / "input" / "fixes.parquet")
    vehicles = np.unique(fixes["vehicle_id"].to_numpy(zero_copy_only=False))
    half = pa.array(vehicles[::2].tolist())
    pq.write_table(fixes.filter(pc.is_in(fixes["vehicle_id"], half)), tmp_path / "half.parquet")
    res = _cli("evaluate", "--run", city, "--test-input", tmp_path / "half.parquet")
    assert res.exit_code == 0, res.output
    ext = city / "external" / "half"
    got = json.loads((ext / "report" / "results.json").read_text())
    own = json.loads((city / "report" / "results.json").read_text())
    assert 0 < got["cases"] < own["cases"]
    # Every route of every router equals the one planned for the same query on RUN itself: the
    # external run's own maps (from half the fleet) are never planned or timed on.
    mine, theirs = (
        _routes(ext / "report" / "routes.parquet"),
        _routes(city / "report" / "routes.parquet"),
    )
    assert len(mine) > 0 and set(mine) <= set(theirs)
    assert all(mine[k] == theirs[k] or (np.isnan(mine[k]) and np.isnan(theirs[k])) for k in mine)
    # The external run is a run of its own with RUN's grid and settings.
    own_m = json.loads((city / "manifest.json").read_text())
    ext_m = json.loads((ext / "manifest.json").read_text())
    assert ext_m["grid"] == own_m["grid"] and ext_m["config"] == own_m["config"]


def test_trips_on_days_without_maps_are_a_clear_error(city: Path, tmp_path: Path) -> None:
    fixes = pq.read_table(city / "input" / "fixes.parquet")
    later = fixes.set_column(
        fixes.schema.get_field_index("ts"),
        "ts",
        pc.add(fixes["ts"], pa.scalar(np.timedelta64(28, "D").astype("timedelta64[ms]"))),
    )
    pq.write_table(later, tmp_path / "later.parquet")
    res = _cli("evaluate", "--run", city, "--test-input", tmp_path / "later.parquet")
    assert res.exit_code == 2 and "no test trips" in res.output and "Traceback" not in res.output


def test_external_options_need_a_test_input(city: Path) -> None:
    res = _cli("evaluate", "--run", city, "--name", "x")
    assert res.exit_code == 2 and "--test-input" in res.output


def test_external_names() -> None:
    assert external_name(Path("/d/heldout-cabs.tar.gz")) == "heldout-cabs"
    assert external_name(Path("x/new cabs.zip")) == "new-cabs"
    assert external_name(Path("...")) == "external"
