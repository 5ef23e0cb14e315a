from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.sparse.csgraph import connected_components

from cabbie.errors import CabbieError
from cabbie.graph import grid_graph
from cabbie.maps import TrafficMaps
from cabbie.simulate.city import CityConfig, build_city, congestion, day_factors, true_maps
from cabbie.simulate.report import headroom
from cabbie.simulate.scenario import generate, simulate_city


@pytest.mark.parametrize("size", [(12, 12), (20, 20), (32, 24)])
def test_layout_has_roads_barriers_and_one_connected_network(size: tuple[int, int]) -> None:
    city = build_city(CityConfig(grid_size=size))
    rows, cols = size
    assert city.passable.shape == size and 0.05 < (~city.passable).mean() < 0.3
    river = round(0.62 * (rows - 1))
    assert (~city.passable[river]).sum() >= cols // 3 and city.passable[river].any()  # bridges
    g = grid_graph(*city.free.shape[1:]).matrix(city.free)
    _n, labels = connected_components(g, directed=True, connection="strong")
    assert len(set(labels[city.passable.ravel()])) == 1  # every open cell reaches every other
    # Blocked cells have no moves; arterials are faster than local streets.
    assert np.isinf(city.free[:, ~city.passable]).all()
    east = city.free[2]
    art = city.arterial & np.roll(city.arterial, -1, axis=1)
    assert np.nanmedian(np.where(np.isfinite(east) & art, east, np.nan)) < np.nanmedian(
        np.where(np.isfinite(east) & ~city.arterial, east, np.nan)
    )


def test_peaks_are_directional_and_offpeak_is_lighter() -> None:
    cfg = CityConfig()
    city = build_city(cfg)
    inbound = city.inbound > 0.7
    outbound = np.roll(city.inbound, 4, axis=0) > 0.7
    am, pm, noon = (congestion(cfg, city, h) for h in (8.7, 18.0, 13.0))
    assert am[inbound].mean() > 1.5 * am[outbound].mean()
    assert pm[outbound].mean() > 1.5 * pm[inbound].mean()
    assert noon.mean() < 0.5 * min(am.mean(), pm.mean())


def test_days_differ_but_share_the_pattern() -> None:
    cfg = CityConfig(days=4)
    city = build_city(cfg)
    rng = np.random.default_rng(0)
    truth = true_maps(cfg, city, day_factors(cfg, city, rng), rng)
    assert truth.shape == (4, 36, 8, 20, 20) and np.isnan(truth[:, :, :, ~city.passable]).all()
    a, b = truth[0].astype(float), truth[1].astype(float)
    assert not np.allclose(a, b, equal_nan=True)
    ok = np.isfinite(a) & np.isfinite(b)
    assert np.corrcoef(a[ok], b[ok])[0, 1] > 0.8


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("city")
    cfg = CityConfig(days=6, trips_per_day=500)
    return out, simulate_city(cfg, out)


def test_scenario_writes_input_truth_run_and_report(small_run: tuple[Path, dict]) -> None:
    out, summary = small_run
    for rel in (
        "input/fixes.parquet",
        "truth/ttm.npz",
        "truth/trips.parquet",
        "truth/paths.parquet",
        "truth/city.npz",
        "ttm.npz",
        "demos.parquet",
        "report/scenario.md",
        "report/maps.png",
        "report/predictors.png",
    ):
        assert (out / rel).exists(), rel
    assert summary["trips"] == 6 * 500 and summary["reached_share"] > 0.99
    c = summary["ingest"]["clean"]
    assert c["rows_in"] == summary["fixes"] == c["rows_kept"] + c["rows_rejected"]
    assert c["rejected"].get("invalid_coordinate", 0) > 0  # the planted garbage is caught
    trips = pq.read_table(out / "truth" / "trips.parquet")
    mins = trips["duration_s"].to_numpy() / 60
    assert 8 < np.median(mins) < 40
    # Every route stays well inside the step cap (Grid.step_cap), so the cap never shapes a route.
    paths = pq.read_table(out / "truth" / "paths.parquet")
    trip = np.stack([paths["day_index"].to_numpy(), paths["trip"].to_numpy()])
    moves = np.unique(trip, axis=1, return_counts=True)[1] - 1
    assert moves.max() < build_city(CityConfig()).grid.step_cap // 2


def test_gps_maps_approach_the_truth(small_run: tuple[Path, dict]) -> None:
    out, _ = small_run
    truth = TrafficMaps.load(out / "truth" / "ttm.npz")
    gps = TrafficMaps.load(out / "ttm.npz")
    assert gps.ttm.shape == truth.ttm.shape and gps.day.tolist() == truth.day.tolist()
    busy = gps.count >= 5
    rel = np.abs(gps.ttm[busy] - truth.ttm[busy]) / truth.ttm[busy]
    assert busy.sum() > 100 and np.median(rel) < 0.1
    fit = _report(small_run)["gps_vs_truth"]
    assert [r["coverage"] for r in fit] == sorted(r["coverage"] for r in fit)  # more trips, more


def _report(run: tuple[Path, dict]) -> dict:
    return run[1]["report"]


def test_report_numbers_are_present_and_plausible(small_run: tuple[Path, dict]) -> None:
    p = _report(small_run)["predictors"]
    assert p["slot_change_peak"] > 2 * p["slot_change_offpeak"] > 0
    assert p["copy_current_error_peak"] > 0.05 and p["ha4_error_peak"] > 0
    h = _report(small_run)["headroom"]
    assert h["cases"] > 50 and h["dijkstra_departure_map_slower_mean"] >= 0


def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    cfg = CityConfig(days=2, trips_per_day=150, grid_size=(12, 12))
    generate(cfg, tmp_path / "a")
    generate(cfg, tmp_path / "b")
    generate(CityConfig(days=2, trips_per_day=150, grid_size=(12, 12), seed=1), tmp_path / "c")
    a, b, c = (pq.read_table(tmp_path / x / "input" / "fixes.parquet") for x in "abc")
    assert a.equals(b) and not a.equals(c)


@pytest.mark.slow
def test_experienced_drivers_beat_naive_and_dijkstra(tmp_path: Path) -> None:
    generate(CityConfig(days=8), tmp_path)
    h = headroom(tmp_path, TrafficMaps.load(tmp_path / "truth" / "ttm.npz"))
    assert h["experienced_driver_slower_mean"] < h["naive_driver_slower_mean"]
    assert h["experienced_driver_slower_mean"] < h["dijkstra_departure_map_slower_mean"]


def test_regimes_set_how_much_the_traffic_moves() -> None:
    """calm < default < volatile in congestion and in how much it changes from one slot to
    the next (what a current map misses); "default" is the demo city exactly."""
    base = {"days": 4, "grid_size": (12, 12), "seed": 1}
    assert CityConfig.with_regime("default", **base) == CityConfig(**base)  # type: ignore[arg-type]
    level, change = {}, {}
    for regime in ("calm", "default", "volatile"):
        cfg = CityConfig.with_regime(regime, **base)
        city = build_city(cfg)
        days = day_factors(cfg, city, np.random.default_rng(0))
        tt = true_maps(cfg, city, days, np.random.default_rng(1)).astype(np.float64)
        log_cong = np.log(tt / city.free[None, None])
        level[regime] = float(np.nanmean(log_cong))
        change[regime] = float(np.nanmean(np.abs(np.diff(log_cong, axis=1))))
    assert level["calm"] < level["default"] < level["volatile"]
    assert change["calm"] < change["default"] < change["volatile"]
    slow = build_city(CityConfig.with_regime("volatile", **base)).free
    free = build_city(CityConfig(**base)).free  # type: ignore[arg-type]
    ok = np.isfinite(free)
    np.testing.assert_allclose(slow[ok], 1.5 * free[ok])
    with pytest.raises(CabbieError, match="--regime"):
        CityConfig.with_regime("stormy", **base)
