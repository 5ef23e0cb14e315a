"""Road networks, map matching and edge maps (``cabbie roads``, ``cabbie match``).

Hand-made OSM files and Beijing-style graphs test the readers; a hand-made street grid with
simulated GPS tests the matcher; a tiny SUMO spider runs the whole chain against SUMO's own
routes (skipped without the ``sumo`` extra); the north-SF extract of ../shared/data is read when
present.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.maps import TrafficMaps
from cabbie.roads.edgemaps import MIN_SHARE, EdgeMaps, build_etm, edge_demos
from cabbie.roads.job import thin
from cabbie.roads.matching import MATCHED, OFF_NETWORK, TOO_SPARSE, MatchConfig, Matcher
from cabbie.roads.network import NetworkError, largest_component, read_network, write_network
from cabbie.roads.readers import parse_maxspeed, read_any, read_beijing, read_osm
from cabbie.run import ArtifactError
from roadcity import LAT0, LON0, STEP, tiny_sumo
from roadcity import osm_grid as _osm

M_PER_DEG = 6_371_000.0 * math.pi / 180.0


def test_an_osm_grid_becomes_two_way_edges_cut_at_every_junction(tmp_path: Path) -> None:
    osm = tmp_path / "city.osm"
    _osm(osm)
    net = read_osm(osm)
    # 4 streets each way, 3 blocks each, both directions.
    assert net.n_nodes == 16 and net.n_edges == 48
    assert set(net.edge_id) >= {"1-2-0", "2-1-0", "1-5-0", "5-1-0"}
    i = list(net.edge_id).index("1-2-0")
    east = STEP * M_PER_DEG * math.cos(math.radians(LAT0))
    assert net.length[i] == pytest.approx(east, rel=0.01)
    assert net.road_class[i] == "residential" and net.speed_source[i] == "default"
    assert net.speed[i] == pytest.approx(30 / 3.6)
    assert not net.oneway.any()
    kept, cut = largest_component(net)
    assert kept.n_edges == 48 and cut.edges_dropped == 0 and cut.components == 1


def test_oneway_tags_speed_tags_and_a_cut_off_street_are_kept_or_counted(tmp_path: Path) -> None:
    far = (
        '<node id="901" lat="39.95" lon="116.40"/><node id="902" lat="39.95" lon="116.401"/>'
        '<node id="903" lat="39.95" lon="116.402"/>'
        '<way id="2001"><nd ref="901"/><nd ref="902"/><nd ref="903"/>'
        '<tag k="highway" v="primary"/><tag k="oneway" v="yes"/><tag k="maxspeed" v="25 mph"/>'
        "</way>"
        # A reversed one-way street along the grid's first row, and a footway (not drivable).
        '<way id="2002"><nd ref="1"/><nd ref="2"/><tag k="highway" v="tertiary"/>'
        '<tag k="oneway" v="-1"/><tag k="maxspeed" v="50"/></way>'
        '<way id="2003"><nd ref="1"/><nd ref="6"/><tag k="highway" v="footway"/></way>'
    )
    osm = tmp_path / "city.osm"
    _osm(osm, extra=far)
    net = read_osm(osm)
    ids = list(net.edge_id)
    # One way, forward; 902 joins no other way, so the street is one edge through it.
    assert "901-903-0" in ids and "903-901-0" not in ids and not any("902" in e for e in ids)
    assert "2-1-1" in ids and "1-2-1" not in ids  # oneway=-1: backward only, a parallel key
    assert not any(e.startswith("1-6-") for e in ids)  # the footway
    k = ids.index("901-903-0")
    assert net.speed[k] == pytest.approx(25 * 0.44704) and net.speed_source[k] == "tagged"
    kept, cut = largest_component(net)
    assert "901-903-0" not in set(kept.edge_id) and "2-1-1" in set(kept.edge_id)
    assert cut.edges_dropped == 1 and cut.nodes_dropped == 2 and cut.length_dropped_m > 100


def test_maxspeed_values() -> None:
    assert parse_maxspeed("50") == pytest.approx(50 / 3.6)
    assert parse_maxspeed("30 mph") == pytest.approx(30 * 0.44704)
    assert parse_maxspeed("40;60") == pytest.approx(40 / 3.6)
    assert parse_maxspeed("none") is None and parse_maxspeed("signals") is None


def test_bad_networks_are_one_line_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty.osm"
    empty.write_text('<?xml version="1.0"?><osm version="0.6"><node id="1" lat="1" lon="1"/></osm>')
    with pytest.raises(NetworkError, match="no drivable edge"):
        read_osm(empty)
    garbage = tmp_path / "garbage.osm"
    garbage.write_bytes(b"\x00\x01 not xml <<<")
    with pytest.raises(NetworkError, match=r"garbage\.osm"):
        read_osm(garbage)
    with pytest.raises(NetworkError, match="cannot tell its format"):
        read_any(_touch(tmp_path / "roads.txt"), None)
    with pytest.raises(NetworkError, match="no such file"):
        read_any(tmp_path / "missing.osm", None)
    with pytest.raises(NetworkError, match="not the beijing-roads folder"):
        read_beijing(tmp_path)


def _touch(path: Path) -> Path:
    path.write_text("x")
    return path


def test_the_beijing_graph_keeps_its_vertex_ids_and_way_attributes(tmp_path: Path) -> None:
    (tmp_path / "map" / "osm_data").mkdir(parents=True)
    (tmp_path / "derived_lonlat").mkdir()
    (tmp_path / "derived_lonlat" / "nodes_lonlat.csv").write_text(
        "node_id,osm_id,lon,lat\n0,100,116.30,39.90\n1,101,116.31,39.90\n2,102,116.31,39.91\n"
    )
    (tmp_path / "map" / "adjacentList.txt").write_text(
        "5\n0 1 0.01\n1 0 0.01\n1 2 0.01\n2 1 0.01\n2 0 0.02\n"
    )
    (tmp_path / "map" / "osm_data" / "beijing.highway.txt").write_text(
        "2\tprimary\t0\t复兴路\t80\n4\tresidential\t0\t\t0\n", encoding="utf-8"
    )
    (tmp_path / "map" / "osm_data" / "beijing.waynodes.txt").write_text("100 101\n101 102\n")
    net = read_beijing(tmp_path)
    ids = list(net.edge_id)
    assert ids == ["0-1", "1-0", "1-2", "2-1", "2-0"]
    assert list(net.node_id) == ["0", "1", "2"]
    assert net.road_class[0] == "primary" and net.name[0] == "复兴路"
    assert net.speed[0] == pytest.approx(80 / 3.6) and net.speed_source[2] == "default"
    assert net.road_class[4] == "unknown"  # no way holds both ends
    assert net.oneway.tolist() == [False, False, False, False, True]
    assert net.length[0] == pytest.approx(0.01 * M_PER_DEG * math.cos(math.radians(39.9)), 0.01)


def test_the_network_tables_round_trip(tmp_path: Path) -> None:
    osm = tmp_path / "city.osm"
    _osm(osm)
    net = read_osm(osm)
    write_network(net, tmp_path / "n.parquet", tmp_path / "e.parquet", fingerprint="f")
    back = read_network(tmp_path / "n.parquet", tmp_path / "e.parquet")
    assert (back.edge_id == net.edge_id).all() and (back.offset == net.offset).all()
    assert np.allclose(back.shape_lon, net.shape_lon) and np.allclose(back.length, net.length)
    shape = pq.read_table(tmp_path / "e.parquet")["shape"][0].as_py()
    assert shape[0] == pytest.approx([LON0, LAT0]) and len(shape) == 2
    assert back.turns is None  # OSM records no turns: every turn is allowed


def test_turns_round_trip_follow_a_cut_and_must_be_the_networks(tmp_path: Path) -> None:
    osm = tmp_path / "city.osm"
    _osm(osm)
    net = read_osm(osm)
    links = net.edge_links().T  # every turn but the U-turns
    net = replace(net, turns=links[: len(links) // 2])
    files = tmp_path / "n.parquet", tmp_path / "e.parquet"
    write_network(net, *files, fingerprint="f", turns=tmp_path / "t.parquet")
    back = read_network(*files, tmp_path / "t.parquet")
    assert back.turns is not None and (back.turns == net.turns).all()
    keep = np.ones(net.n_edges, dtype=bool)
    keep[int(net.turns[0, 1])] = False  # cut an edge some turn leads onto
    cut = net.edges_subset(keep)
    assert cut.turns is not None and len(cut.turns) < len(net.turns)
    assert (cut.edge_id[cut.turns] == net.edge_id[net.turns[keep[net.turns].all(axis=1)]]).all()
    write_network(net, *files, fingerprint="g")  # the edges re-made, the turns left stale
    with pytest.raises(ArtifactError, match="another network"):
        read_network(*files, tmp_path / "t.parquet")
    write_network(replace(net, turns=None), *files, fingerprint="g", turns=tmp_path / "t.parquet")
    assert not (tmp_path / "t.parquet").exists()


def _drive(net_path: Path, route: list[tuple[int, int]], every_s: float, noise_m: float, seed: int):
    """Return (lon, lat, t) of a car at 10 m/s along grid nodes ``route`` ((row, col) each),
    a fix every ``every_s`` with Gaussian noise."""
    rng = np.random.default_rng(seed)
    pts = np.array([(LON0 + c * STEP, LAT0 + r * STEP) for r, c in route])
    k = math.cos(math.radians(LAT0))
    seg = np.hypot(np.diff(pts[:, 0]) * M_PER_DEG * k, np.diff(pts[:, 1]) * M_PER_DEG)
    cum = np.r_[0, np.cumsum(seg)]
    d = np.arange(0, cum[-1], 10.0 * every_s)
    lon = np.interp(d, cum, pts[:, 0]) + rng.normal(0, noise_m, len(d)) / (M_PER_DEG * k)
    lat = np.interp(d, cum, pts[:, 1]) + rng.normal(0, noise_m, len(d)) / M_PER_DEG
    return lon, lat, 1_700_000_000.0 + d / 10.0


def test_a_noisy_drive_is_matched_to_the_streets_it_took(tmp_path: Path) -> None:
    osm = tmp_path / "city.osm"
    _osm(osm, n=5)
    net = read_osm(osm)
    matcher = Matcher(net, MatchConfig(), tmp_path / "ubodt")
    # Along the first row, up the fourth column, back west along the third row.
    route = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 3), (2, 3), (2, 2), (2, 1)]
    lon, lat, t = _drive(osm, route, every_s=15, noise_m=8, seed=1)
    far_lon, far_lat = 117.0 + np.array([0.0, 0.005, 0.01]), np.full(3, 40.5)  # no road
    all_lon = np.concatenate([lon, [lon[0]], far_lon])
    all_lat = np.concatenate([lat, [lat[0]], far_lat])
    all_t = np.concatenate([t, [t[0]], t[:3]])
    start = np.array([0, len(lon), len(lon) + 1, len(lon) + 4])
    res = matcher.match_trips(start, all_lon, all_lat, all_t)
    assert res.status == [MATCHED, TOO_SPARSE, OFF_NETWORK]
    tr = res.traversals
    assert (tr.trip == 0).all()
    n_id = lambda r, c: r * 5 + c + 1  # noqa: E731
    want = [f"{n_id(*a)}-{n_id(*b)}-0" for a, b in itertools.pairwise(route)]
    got = [str(net.edge_id[e]) for e in tr.edge]
    # The first and last edges are driven in part: the rest is the route, whole.
    assert got == want[: len(got)] and len(got) >= len(want) - 1
    assert np.allclose(tr.share[1:-1], 1.0, atol=0.05) and 0 < tr.share[0] <= 1
    assert (np.diff(tr.t_enter) >= 0).all() and (tr.t_exit >= tr.t_enter).all()
    assert tr.t_enter[0] == pytest.approx(t[0]) and tr.t_exit[-1] == pytest.approx(t[-1])
    assert tr.fixes.sum() == len(lon) == res.fixes_matched[0]


def test_thinning_keeps_the_first_fix_of_every_interval_and_the_last() -> None:
    t = np.array([0, 30, 60, 90, 120, 150, 1000, 1030, 1060], dtype=float)
    start = np.array([0, 6, 9])
    assert thin(start, t, 60).tolist() == [0, 2, 4, 5, 6, 8]
    assert thin(start, t, 30).tolist() == list(range(9))


def _axes() -> TrafficMaps:
    return TrafficMaps(
        ttm=np.zeros((2, 3, 8, 1, 1), np.float32),
        count=np.zeros((2, 3, 8, 1, 1), np.int32),
        day=np.array(["2026-03-02", "2026-03-03"], dtype="datetime64[D]"),
        slot_start=np.array([8 * 3600, 8 * 3600 + 1200, 8 * 3600 + 2400]),
        grid=None,  # type: ignore[arg-type]
        slot_s=1200,
        tz="UTC",
        stat="mean",
    )


def test_edge_maps_scale_a_partly_driven_edge_and_skip_short_pieces() -> None:
    day2_0810 = float(np.datetime64("2026-03-03T08:10", "s").astype(np.int64))
    edge = np.array([0, 0, 1, 1, 2])
    t_in = np.array([day2_0810, day2_0810 + 60, day2_0810, day2_0810 + 1200, day2_0810])
    t_out = t_in + np.array([30.0, 50.0, 20.0, 20.0, 5.0])
    share = np.array([1.0, 1.0, 0.5, 1.0, MIN_SHARE / 2])
    maps = build_etm(edge, t_in, t_out, share, np.array(["a", "b", "c"]), _axes())
    assert maps.etm.shape == (2, 3, 3)
    assert maps.etm[1, 0, 0] == pytest.approx(40.0) and maps.count[1, 0, 0] == 2
    assert maps.etm[1, 0, 1] == pytest.approx(40.0)  # 20 s for half the edge
    assert maps.etm[1, 1, 1] == pytest.approx(20.0)  # entered in the next slot
    assert np.isnan(maps.etm[1, 0, 2]) and np.isnan(maps.etm[0]).all()
    demos = edge_demos(np.array([7, 7, 8]), np.array([0, 1, 0]), np.array([0, 1, 2]),
                       t_in[:3], np.array([10, 11, 12]), _axes())  # fmt: skip
    assert demos["next_edge"].to_pylist() == [1, -1, -1]
    assert demos["dest_node"].to_pylist() == [11, 11, 12]
    assert demos["slot"].to_pylist() == [0, 0, 0]


@pytest.mark.slow
def test_a_sumo_city_is_matched_onto_its_own_net_against_sumos_routes(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    from cabbie.roads import job
    from cabbie.simulate.sumo import scenario

    run = tmp_path / "run"
    scenario.simulate_sumo(tiny_sumo(), run, say=lambda m: None)  # type: ignore[arg-type]
    edges = pq.read_table(run / "roads" / "edges.parquet")
    routes = pq.read_table(run / "truth" / "routes.parquet")
    assert routes.num_rows > 100 and set(routes.column("edges")[0].as_py()) <= set(
        edges["edge_id"].to_pylist()
    )
    truth = EdgeMaps.load(run / "truth" / "etm.npz")
    assert truth.etm.shape == (2, 3, edges.num_rows) and np.isfinite(truth.etm).all()
    res = CliRunner().invoke(app, ["match", "--run", str(run)])
    assert res.exit_code == 0, res.output
    s = job.run_match(run, MatchConfig())  # kept: nothing is matched again
    assert s["trips_by_status"]["matched"] >= 0.95 * s["trips"]
    acc = s["accuracy"]
    assert acc["trips"] > 100 and acc["precision"] > 0.85 and acc["recall"] > 0.95
    trav = pq.read_table(run / "roads" / "traversals.parquet")
    assert set(trav["edge_id"].to_pylist()) <= set(edges["edge_id"].to_pylist())
    rejects = pq.read_table(run / "roads" / "match_rejects.parquet")
    assert rejects.num_rows == s["trips"] - s["trips_by_status"]["matched"]
    gps = EdgeMaps.load(run / "roads" / "etm.npz")
    assert gps.etm.shape == truth.etm.shape and np.isfinite(gps.etm).sum() > 20
    assert s["etm_vs_truth"]["coverage"] > 0
    manifest = pq.read_metadata(run / "roads" / "traversals.parquet")
    assert manifest.num_rows == s["traversals"]
    res = CliRunner().invoke(app, ["roads-geojson", "--run", str(run), "--routes", "5"])
    assert res.exit_code == 0, res.output
    geo = json.loads((run / "roads" / "edges.geojson").read_text())
    assert len(geo["features"]) == edges.num_rows
    props = [f["properties"] for f in geo["features"]]
    assert any(p["gps_speed_mps"] for p in props) and all(p["true_speed_mps"] for p in props)
    routes_geo = json.loads((run / "roads" / "routes.geojson").read_text())["features"]
    first = trav.filter(pc.equal(trav["trip_id"], routes_geo[0]["properties"]["trip_id"]))
    assert (
        len(routes_geo) == 5
        and routes_geo[0]["properties"]["edges"] == first["edge_id"].to_pylist()
    )


@pytest.mark.slow
def test_a_match_cut_short_resumes_and_a_far_network_is_refused(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    from cabbie.roads import job
    from cabbie.simulate.sumo import scenario

    run = tmp_path / "run"
    scenario.simulate_sumo(tiny_sumo(days=1), run, say=lambda m: None)  # type: ignore[arg-type]
    real = Matcher.match_trips
    calls: list[int] = []

    def once_then_die(self: Matcher, *a: object, **k: object) -> object:
        calls.append(1)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(self, *a, **k)  # type: ignore[arg-type]

    old = job.CHUNK_TRIPS
    job.CHUNK_TRIPS = 20
    Matcher.match_trips = once_then_die  # type: ignore[method-assign]
    try:
        with pytest.raises(KeyboardInterrupt):
            job.run_match(run, MatchConfig())
        assert len(list((run / "roads" / "match").glob("part-*.parquet"))) == 1
        calls.clear()
        Matcher.match_trips = real  # type: ignore[method-assign]
        done = job.run_match(run, MatchConfig())
    finally:
        job.CHUNK_TRIPS = old
        Matcher.match_trips = real  # type: ignore[method-assign]
    assert done["trips"] > 20 and not list((run / "roads" / "match").glob("part-*"))
    (run / "roads" / "edges.parquet").unlink()
    res = CliRunner().invoke(app, ["match", "--run", str(run)])
    assert res.exit_code == 2 and "run `cabbie roads` first" in res.output
    assert "Traceback" not in res.output
    osm = tmp_path / "far.osm"
    _osm(osm)  # Beijing west of the spider's box: no fix near it
    res = CliRunner().invoke(app, ["roads", "--run", str(run), "--net", str(osm)])
    assert res.exit_code == 2 and "does not overlap" in res.output
    assert "Traceback" not in res.output


@pytest.mark.realdata
def test_the_north_sf_extract_and_the_beijing_graph_are_read(shared_data: Path) -> None:
    osm = shared_data / "osm-sf" / "san-francisco-north.osm"
    net, cut = largest_component(read_osm(osm))
    assert 5000 < net.n_edges < 7000 and cut.edges_dropped < 0.05 * net.n_edges
    x0, y0, x1, y1 = net.bounds()
    assert -122.50 < x0 < x1 < -122.39 and 37.77 < y0 < y1 < 37.82
    assert {"primary", "secondary", "residential"} <= set(net.road_class)
    beijing, cut = largest_component(read_beijing(shared_data / "beijing-roads"))
    assert beijing.n_edges > 50_000 and "0-4730" in set(beijing.edge_id)
    assert cut.edges_dropped > 0 and cut.components > 1
