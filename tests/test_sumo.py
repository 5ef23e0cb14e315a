"""SUMO as a second source of data and truth (``cabbie simulate sumo``).

The aggregation of edge travel times to grid moves, the taxis' expectations and the clear
message when SUMO is missing need no SUMO; the end-to-end test on a tiny spider (a few km,
1.5 simulated hours a day) skips cleanly when the ``sumo`` extra is not installed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.maps import TrafficMaps
from cabbie.run import read_manifest, read_parquet
from cabbie.simulate.sumo import tools
from cabbie.simulate.sumo.fleet import anticipate, history
from cabbie.simulate.sumo.roads import Network
from cabbie.simulate.sumo.truth import DETOUR, move_times, read_edge_data
from roadcity import tiny_sumo

E, N, W, NE = 2, 0, 6, 1  # direction indices (N, NE, E, SE, S, SW, W, NW)
M_PER_DEG = 6_371_000.0 * math.pi / 180.0


def _grid() -> Grid:
    """A 3x3 grid of about 1 km cells."""
    return Grid(116.0, 40.0, 116.0 + 3 * 1000 / (M_PER_DEG * math.cos(math.radians(40.015))),
                40.0 + 3 * 1000 / M_PER_DEG, rows=3, cols=3)  # fmt: skip


def _network(grid: Grid, roads: list[tuple[float, float, float, float, float]]) -> Network:
    """Return a net of straight edges (lon0, lat0, lon1, lat1, speed), 10 pieces each."""
    p_edge, p_lon, p_lat, p_e, p_n, p_len, length = [], [], [], [], [], [], []
    for i, (lon0, lat0, lon1, lat1, _) in enumerate(roads):
        coslat = math.cos(math.radians((lat0 + lat1) / 2))
        east, north = (lon1 - lon0) * M_PER_DEG * coslat, (lat1 - lat0) * M_PER_DEG
        seg = math.hypot(east, north)
        f = (np.arange(10) + 0.5) / 10
        p_edge += [i] * 10
        p_lon += list(lon0 + f * (lon1 - lon0))
        p_lat += list(lat0 + f * (lat1 - lat0))
        p_e += [east / seg] * 10
        p_n += [north / seg] * 10
        p_len += [seg / 10] * 10
        length.append(seg)
    n = len(roads)
    return Network(
        edges=tuple(f"e{i}" for i in range(n)),
        length=np.array(length),
        speed=np.array([r[4] for r in roads]),
        lanes=np.ones(n, dtype=np.int64),
        radius=np.zeros(n),
        end_lon=np.array([r[2] for r in roads]),
        end_lat=np.array([r[3] for r in roads]),
        piece_edge=np.array(p_edge, dtype=np.int64),
        piece_lon=np.array(p_lon),
        piece_lat=np.array(p_lat),
        piece_east=np.array(p_e),
        piece_north=np.array(p_n),
        piece_len=np.array(p_len),
    )


def _lonlat(grid: Grid, row: float, col: float) -> tuple[float, float]:
    """Return lon/lat of fractional grid coordinates (row from the north edge)."""
    lon = grid.min_lon + col * (grid.max_lon - grid.min_lon) / grid.cols
    lat = grid.max_lat - row * (grid.max_lat - grid.min_lat) / grid.rows
    return lon, lat


def test_an_eastbound_road_gives_its_cells_pace_to_the_east_and_a_detour_elsewhere() -> None:
    grid = _grid()
    a, b = _lonlat(grid, 1.5, 0.0), _lonlat(grid, 1.5, 3.0)
    net = _network(grid, [(*a, *b, 10.0)])
    tt = np.array([[300.0], [600.0]])  # two slots: 10 m/s, then 5 m/s over 3 km
    maps = move_times(grid, net, tt)
    w = grid.cell_size_m[1]
    pace = tt[:, 0] / net.length[0]
    for s in range(2):
        np.testing.assert_allclose(maps[s, E, 1, 0], w * pace[s], rtol=1e-6)
        np.testing.assert_allclose(maps[s, E, 1, 1], w * pace[s], rtol=1e-6)
        # West: no road heads that way, so the cell's best pace counts double.
        np.testing.assert_allclose(maps[s, W, 1, 2], DETOUR * w * pace[s], rtol=1e-6)
    # The rows above and below hold no road: not passable, and no move leads into them.
    assert np.isnan(maps[:, :, 0, :]).all() and np.isnan(maps[:, :, 2, :]).all()
    assert np.isnan(maps[:, N, 1, :]).all()
    assert np.isnan(maps[:, E, 1, 2]).all()  # off the grid


def test_the_fastest_road_heading_that_way_sets_the_time_and_a_diagonal_costs_more() -> None:
    grid = _grid()
    slow = (*_lonlat(grid, 1.3, 0.0), *_lonlat(grid, 1.3, 3.0), 5.0)
    fast = (*_lonlat(grid, 1.7, 0.0), *_lonlat(grid, 1.7, 3.0), 20.0)
    diagonal = (*_lonlat(grid, 3.0, 0.0), *_lonlat(grid, 0.0, 3.0), 10.0)  # SW -> NE corner
    net = _network(grid, [slow, fast, diagonal])
    tt = (net.length / net.speed)[None, :]
    maps = move_times(grid, net, tt)
    h, w = grid.cell_size_m
    np.testing.assert_allclose(maps[0, E, 1, 1], w / 20.0, rtol=1e-6)  # the fast road wins
    # Cell (2, 0) has only the diagonal (at about 45 degrees to east and to north).
    cos = h / math.hypot(w, h)
    np.testing.assert_allclose(maps[0, N, 2, 0], h / 10.0 / cos, rtol=1e-3)
    np.testing.assert_allclose(maps[0, NE, 2, 0], math.hypot(w, h) / 10.0, rtol=1e-3)
    # Slowing the fast road in a slot makes that slot slower there, not the other.
    tt2 = np.vstack([tt, tt * np.array([1.0, 3.0, 1.0])])
    maps2 = move_times(grid, net, tt2)
    assert maps2[1, E, 1, 1] > maps2[0, E, 1, 1]
    # ... down to the next best road that way: the diagonal through the centre cell.
    via_diagonal = w / 10.0 / (w / math.hypot(w, h))
    np.testing.assert_allclose(
        maps2[1, E, 1, 1], min(w / 5.0, 3 * w / 20.0, via_diagonal), rtol=1e-3
    )


def test_a_road_that_only_touches_a_cell_does_not_make_it_passable() -> None:
    grid = _grid()
    h = grid.cell_size_m[0]
    # 3 km east along row 1, then a 30 m stub north into row 0.
    lon, lat = _lonlat(grid, 1.0 + 20 / h, 1.5)
    stub = (lon, lat, lon, lat + 50 / M_PER_DEG, 10.0)
    net = _network(grid, [(*_lonlat(grid, 1.5, 0.0), *_lonlat(grid, 1.5, 3.0), 10.0), stub])
    maps = move_times(grid, net, (net.length / net.speed)[None, :])
    assert np.isnan(maps[0, :, 0, 1]).all()  # 30 m of the stub in (0, 1): below MIN_ROAD_M
    assert np.isfinite(maps[0, E, 1, 1])


def test_edge_data_slots_and_free_flow_where_no_vehicle_passed(tmp_path: Path) -> None:
    grid = _grid()
    net = _network(grid, [(*_lonlat(grid, 1.5, 0.0), *_lonlat(grid, 1.5, 3.0), 10.0)] * 2)
    path = tmp_path / "edgedata.xml"
    path.write_text(
        '<meandata>\n<interval begin="28800.00" end="30000.00" id="slots">\n'
        '<edge id="e0" traveltime="400.5"/>\n</interval>\n'
        '<interval begin="30000.00" end="31200.00" id="slots">\n'
        '<edge id="e1" traveltime="350"/><edge id="other" traveltime="9"/>\n'
        "</interval>\n</meandata>\n"
    )
    tt = read_edge_data(path, net, begin_s=28800, slot_s=1200, n_slots=3)
    free = net.length[0] / 10.0
    np.testing.assert_allclose(tt, [[400.5, free], [free, 350.0], [free, free]])


def test_taxis_expect_todays_deviation_to_fade_by_half_a_slot() -> None:
    known = np.full((4, 2), 100.0)
    out = anticipate(known, 1, np.array([4.0, 1.0]))
    np.testing.assert_allclose(out[:, 0], [400.0, 200.0, 100 * 4**0.25])
    np.testing.assert_allclose(out[:, 1], 100.0)
    days = [np.full((2, 1), v) for v in (1.0, 50.0, 3.0)]
    np.testing.assert_allclose(history(days, np.zeros((2, 1))), 3.0)  # median, not the mean
    np.testing.assert_allclose(history([], np.ones((2, 1))), 1.0)  # the equilibrium's


def test_a_missing_sumo_is_one_clear_line_not_a_traceback(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    real = tools.find_spec
    monkeypatch.setattr(tools, "find_spec", lambda n: None if n == "libsumo" else real(n))
    with pytest.raises(tools.SumoMissingError, match=r"pip install .*\[sumo\].*libsumo"):
        tools.require_sumo()
    res = CliRunner().invoke(app, ["simulate", "sumo", "--out", str(tmp_path / "run")])
    assert res.exit_code == 2
    assert "SUMO is not installed" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "run").exists()


def _tiny(**kw: object) -> Any:
    """The road tests' tiny spider (``roadcity.tiny_sumo``) with 200 fares a day."""
    return tiny_sumo(**{"fares_per_day": 570, **kw})


def test_a_tiny_spider_end_to_end_into_the_normal_ingest(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    from cabbie.simulate.sumo import scenario

    cfg = _tiny()
    run = tmp_path / "run"
    summary = scenario.simulate_sumo(cfg, run, say=lambda m: None)
    assert summary["fares"] > 100 and summary["vehicle_updates_per_s"] > 0
    gps = TrafficMaps.load(run / "ttm.npz")
    truth = TrafficMaps.load(run / "truth" / "ttm.npz")
    assert gps.ttm.shape == truth.ttm.shape == (2, 3, 8, 8, 8)
    assert (truth.day == gps.day).all() and (truth.slot_start == gps.slot_start).all()
    seen = np.isfinite(gps.ttm)
    assert seen.sum() > 200  # the ingest made maps with data
    assert (seen & ~np.isfinite(truth.ttm)).mean() < 0.01 * max(seen.mean(), 1e-9) + 0.01
    manifest = read_manifest(run)
    assert manifest["sumo"]["vehicle_updates_per_s"] > 0
    assert (
        manifest["stages"]["clean"]["trips"] > 100
        if "trips" in manifest["stages"].get("clean", {})
        else True
    )
    trips = read_parquet(run / "truth" / "trips.parquet", ["vehicle_id", "depart", "reached"])
    assert trips.num_rows == summary["fares"] and np.mean(trips["reached"].to_numpy()) > 0.5
    fixes = read_parquet(run / "input" / "fixes.parquet", ["vehicle_id", "ts", "occupied"])
    assert fixes.num_rows == summary["fixes"] and not all(fixes["occupied"].to_pylist())

    # A re-run with the same settings simulates nothing again.
    def no_sim(*args: object, **kwargs: object) -> None:
        raise AssertionError("a day was simulated again")

    real = scenario.simulate_day
    scenario.simulate_day = no_sim  # type: ignore[assignment]
    try:
        again = scenario.simulate_sumo(cfg, run, say=lambda m: None)
    finally:
        scenario.simulate_day = real
    assert again["fixes"] == summary["fixes"]


def test_a_users_net_without_projection_is_placed_on_the_bbox(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    from cabbie.simulate.sumo.network import build_net, has_projection, read_network

    plain = tmp_path / "grid.net.xml"
    tools.run_tool(
        "netgenerate", "--grid", "--grid.number", "3", "--grid.length", "400", "-o", str(plain)
    )
    assert not has_projection(plain)
    cfg = _tiny(net=str(plain))
    net_file = build_net(cfg, tmp_path / "net")  # type: ignore[arg-type]
    assert has_projection(net_file)
    net = read_network(net_file)
    grid = Grid.from_spec("116.36,39.895,116.40,39.925", "8x8")
    assert grid.contains(net.piece_lon, net.piece_lat).all()
    centre = (np.mean(net.piece_lon), np.mean(net.piece_lat))
    assert abs(centre[0] - 116.38) < 2e-3 and abs(centre[1] - 39.91) < 2e-3


def test_a_net_with_its_own_projection_sets_the_grid_to_its_bounds(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    from cabbie.simulate.sumo.network import build_net, grid_bbox, read_network

    spider = _tiny()
    projected = build_net(spider, tmp_path / "spider")  # type: ignore[arg-type]
    assert grid_bbox(spider, read_network(projected)) == spider.bbox  # type: ignore[attr-defined]
    users = _tiny(net=str(projected))
    net = read_network(build_net(users, tmp_path / "users"))  # type: ignore[arg-type]
    box = Grid.from_spec(grid_bbox(users, net), "8x8")  # type: ignore[arg-type]
    assert box.contains(net.piece_lon, net.piece_lat).all()
    assert (
        Grid.from_spec(spider.bbox, "8x8")
        .contains(  # type: ignore[attr-defined]
            [box.min_lon, box.max_lon], [box.min_lat, box.max_lat]
        )
        .all()
    )


def test_the_microscopic_model_runs_the_same_scenario(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    from cabbie.simulate.sumo import scenario

    summary = scenario.simulate_sumo(
        _tiny(days=1, micro=True), tmp_path / "run", say=lambda m: None
    )
    assert summary["model"] == "microscopic" and summary["fares"] > 50
    assert np.isfinite(TrafficMaps.load(tmp_path / "run" / "ttm.npz").ttm).sum() > 50


def test_a_fix_sumo_had_no_position_for_does_not_spoil_the_others() -> None:
    from cabbie.simulate.sumo.config import SumoConfig
    from cabbie.simulate.sumo.fleet import gps

    cfg = SumoConfig(dropout=0.0, garbage=0.0)
    lon, lat, kept = gps(
        cfg, np.array([116.3, np.inf, 116.31]), np.array([39.9, np.inf, 39.91]),
        np.random.default_rng(0),
    )  # fmt: skip
    assert np.isfinite(lon[[0, 2]]).all() and np.isfinite(lat[[0, 2]]).all() and kept.all()
    assert abs(lon[0] - 116.3) < 1e-3 and abs(lat[2] - 39.91) < 1e-3


def test_a_bad_net_is_refused_in_one_line(tmp_path: Path) -> None:
    from cabbie.errors import CabbieError
    from cabbie.simulate.sumo.config import SumoConfig

    for net in (str(tmp_path / "missing.osm"), str(tmp_path)):
        with pytest.raises(CabbieError, match="--net"):
            SumoConfig(net=net)
    (tmp_path / "city.txt").write_text("x")
    with pytest.raises(CabbieError, match=r"\.net\.xml / \.osm"):
        SumoConfig(net=str(tmp_path / "city.txt"))


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--hours", "8"], "--hours 8: need two numbers like 8-11"),
        (["--hours", "11-8"], "hours 11.0-8.0: need 0 <= start < end <= 24"),
        (["--spider", "2x2"], "spider 2 arms x 2 rings: need >= 3 x 2"),
        (["--spider", "8"], "--spider 8: need two numbers like 12x8"),
    ],
)
def test_bad_hours_or_spider_are_one_line(tmp_path: Path, option: list[str], message: str) -> None:
    res = CliRunner().invoke(app, ["simulate", "sumo", "--out", str(tmp_path / "r"), *option])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "r").exists()


def _osm_grid(path: Path, lon0: float, lat0: float, n: int, step_deg: float) -> None:
    """Write an OSM file of an n x n street grid (two-way residential streets) from (lon0, lat0)."""
    nodes, ways = [], []
    node_id = {}
    for i in range(n):
        for j in range(n):
            k = len(node_id) + 1
            node_id[i, j] = k
            lon, lat = lon0 + j * step_deg, lat0 + i * step_deg
            nodes.append(f'<node id="{k}" version="1" lat="{lat:.7f}" lon="{lon:.7f}"/>')
    way = 1000
    for i in range(n):
        for refs in ([node_id[i, j] for j in range(n)], [node_id[j, i] for j in range(n)]):
            way += 1
            nd = "".join(f'<nd ref="{r}"/>' for r in refs)
            ways.append(f'<way id="{way}" version="1">{nd}<tag k="highway" v="residential"/></way>')
    path.write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<osm version="0.6" generator="test">\n'
        + "\n".join(nodes + ways)
        + "\n</osm>\n"
    )


def test_an_osm_file_becomes_the_net_with_its_own_lon_lat(tmp_path: Path) -> None:
    """``--net city.osm``: netconvert turns the streets into a net whose geometry comes back in
    the OSM file's own lon/lat, and the grid is laid over it."""
    pytest.importorskip("libsumo")
    from cabbie.simulate.sumo.config import SumoConfig
    from cabbie.simulate.sumo.network import build_net, grid_bbox, read_network

    osm = tmp_path / "city.osm"
    _osm_grid(osm, 116.30, 39.90, n=4, step_deg=0.004)  # about 340 m x 445 m blocks
    cfg = SumoConfig(net=str(osm))
    net = read_network(build_net(cfg, tmp_path / "net"))
    # 4 streets each way, 3 blocks long, both directions: 48 edges between 16 nodes, less
    # those netconvert joins through the 4 corners (nodes of two streets only).
    assert 40 <= len(net.edges) <= 48
    assert np.allclose(net.length.sum(), 2 * (12 * 0.004 * 111_195 * np.cos(np.radians(39.906))
                       + 12 * 0.004 * 111_195), rtol=0.05)  # fmt: skip
    assert net.piece_lon.min() > 116.30 - 1e-3 and net.piece_lon.max() < 116.312 + 1e-3
    assert net.piece_lat.min() > 39.90 - 1e-3 and net.piece_lat.max() < 39.912 + 1e-3
    min_lon, min_lat, max_lon, max_lat = (float(x) for x in grid_bbox(cfg, net).split(","))
    assert min_lon <= net.piece_lon.min() and net.piece_lon.max() <= max_lon
    assert min_lat <= net.piece_lat.min() and net.piece_lat.max() <= max_lat


def test_an_osm_city_runs_through_the_scenario_into_the_normal_ingest(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    from cabbie.simulate.sumo import scenario

    osm = tmp_path / "city.osm"
    _osm_grid(osm, 116.30, 39.90, n=6, step_deg=0.004)
    cfg = _tiny(net=str(osm), grid_size=(5, 5))
    run = tmp_path / "run"
    summary = scenario.simulate_sumo(cfg, run, say=lambda m: None)  # type: ignore[arg-type]
    assert summary["fares"] > 50
    gps = TrafficMaps.load(run / "ttm.npz")
    truth = TrafficMaps.load(run / "truth" / "ttm.npz")
    assert gps.ttm.shape == truth.ttm.shape == (2, 3, 8, 5, 5)
    # The grid lies over the OSM streets' own lon/lat, and both maps have data.
    assert 116.29 < gps.grid.min_lon < gps.grid.max_lon < 116.33
    assert 39.89 < gps.grid.min_lat < gps.grid.max_lat < 39.93
    assert np.isfinite(gps.ttm).sum() > 20 and np.isfinite(truth.ttm).mean() > 0.3


def test_a_named_city_sets_its_net_zone_and_demand_and_says_what_is_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from cabbie.simulate.sumo.config import SF_OSM, SumoConfig, city_config

    assert city_config("spider", days=3) == SumoConfig(days=3)
    with pytest.raises(CabbieError, match="--city nope: choose one of spider, sf"):
        city_config("nope")
    monkeypatch.setenv("CABBIE_SHARED_DATA", str(tmp_path))
    with pytest.raises(CabbieError, match=r"osm-sf/san-francisco-north\.osm is not there"):
        city_config("sf")
    (tmp_path / SF_OSM).parent.mkdir(parents=True)
    (tmp_path / SF_OSM).write_text("<osm/>")
    sf = city_config("sf", background_per_day=500)
    assert sf.net == str(tmp_path / SF_OSM) and sf.tz == "America/Los_Angeles"
    assert sf.background_per_day == 500 and sf.cut.startswith("-122.485,")
    # The settings added for it leave the fingerprint of a spider run as it was.
    assert "tz" not in SumoConfig().settings() and "cut" in sf.settings()
    with pytest.raises(CabbieError, match="cut 1,2: need min_lon"):
        SumoConfig(cut="1,2")


@pytest.mark.slow
def test_the_north_sf_extract_becomes_a_net_cut_to_its_box(
    tmp_path: Path, shared_data: Path
) -> None:
    from cabbie.simulate.sumo.config import SF_OSM, city_config
    from cabbie.simulate.sumo.network import build_net, read_network

    if not (shared_data / SF_OSM).exists():
        pytest.skip("no north-SF extract")
    cfg = city_config("sf", net=str(shared_data / SF_OSM))
    net = read_network(build_net(cfg, tmp_path))
    x0, y0, x1, y1 = (float(v) for v in cfg.cut.split(","))
    assert len(net.edges) > 4000
    inside = (net.piece_lon > x0 - 0.003) & (net.piece_lon < x1 + 0.003)
    inside &= (net.piece_lat > y0 - 0.003) & (net.piece_lat < y1 + 0.003)
    assert inside.mean() > 0.97  # edges crossing the box are kept whole


def test_simulated_hours_are_a_cut_of_the_weekday_not_a_squeeze_of_it() -> None:
    """``--hours`` keeps the weekday's trips that fall in the window, the same ones a whole day
    draws there; none of the evening peak is piled up at the window's end."""
    from cabbie.simulate.sumo.config import tiny_spider
    from cabbie.simulate.sumo.demand import od_trips

    grid = _grid()
    net = _network(grid, [(*_lonlat(grid, 1.5, 0.0), *_lonlat(grid, 1.5, 3.0), 10.0)] * 4)
    day, cut = tiny_spider(hours=(8.0, 20.0)), tiny_spider(hours=(8.0, 11.0))
    whole = od_trips(20_000, day, net, np.random.default_rng(3))
    part = od_trips(20_000, cut, net, np.random.default_rng(3))
    inside = whole.depart < cut.end_s
    np.testing.assert_array_equal(part.depart, whole.depart[inside])
    np.testing.assert_array_equal(part.kind, whole.kind[inside])
    assert part.depart.min() >= cut.begin_s and part.depart.max() < cut.end_s
    assert not np.any(part.kind == 2)  # the evening peak (18:00, sd 30 min) is outside 08-11
    last_minute = np.mean(part.depart >= cut.end_s - 60)
    assert last_minute < 0.01  # before: 40% of the trips (the evening's) departed here
