"""``cabbie roads`` and ``cabbie match``: the road network of a run, its trips matched onto it,
the edge maps and edge-level demonstrations.

Stages (each kept on a re-run only when its stage.json fingerprint, a hash of its settings and
the bytes of its inputs, matches):

1. ``roads`` (RUN/roads/stage.json): a network file -> nodes.parquet, edges.parquet (the
   largest strongly connected component; what was cut is counted); refused if no fix of the run
   lies within its bounds.
2. ``match`` (RUN/roads/match/stage.json): points + trips + edges -> traversals.parquet and
   match_rejects.parquet, then etm.npz and demos.parquet. Trips are matched in chunks, each
   written as it finishes (RUN/roads/match/part-*.parquet, recording the fingerprint), so an
   interrupted match resumes at the first chunk not done. With a simulator's truth
   (RUN/truth/routes.parquet) the accuracy is measured too.

The manifest gets the counts under ``roads``.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Any

import fastmm
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cabbie.maps import TrafficMaps
from cabbie.progress import Progress
from cabbie.roads.accuracy import accuracy, matched_routes, true_windows
from cabbie.roads.edgemaps import EdgeMaps, build_etm, edge_demos
from cabbie.roads.matching import MATCHED, STATUSES, MatchConfig, Matcher, TripResult
from cabbie.roads.network import (
    NetworkError,
    RoadNetwork,
    largest_component,
    read_network,
    write_network,
    write_turns,
)
from cabbie.roads.readers import guess_format, read_any
from cabbie.run import (
    Run,
    RunError,
    fingerprint,
    made_with,
    read_parquet,
    write_json,
    write_parquet,
)

#: Trips matched per chunk (one part file each: the unit of resume).
CHUNK_TRIPS = 5000
#: Bumped when the matching or its outputs change meaning (part of the fingerprint).
MATCH_VERSION = 6
#: A fix is near the network if it lies inside the network's bounds padded by this (degrees,
#: about 500 m).
PAD_DEG = 0.005
_MS = pa.timestamp("ms", tz="UTC")

TRAVERSALS_SCHEMA = pa.schema(
    [
        ("trip_id", pa.int64()),
        ("seq", pa.int32()),
        ("edge", pa.int32()),  # row of edges.parquet
        ("edge_id", pa.string()),  # the network's own id
        ("t_enter", _MS),
        ("t_exit", _MS),
        ("share", pa.float64()),  # of the edge's length driven
        ("fixes", pa.int32()),  # fixes matched onto the edge
    ]
)
STATUS_SCHEMA = pa.schema(
    [
        ("trip_id", pa.int64()),
        ("status", pa.string()),  # matched, too_sparse, off_network, broken_path
        ("n_fixes", pa.int32()),
        ("fixes_matched", pa.int32()),
    ]
)


def _net_inputs(path: Path) -> list[Path]:
    """Return the files whose bytes make a network (a folder: every file in it)."""
    p = Path(path)
    return sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]


def build_roads(run_dir: Path, net_path: Path, fmt: str | None = None) -> dict[str, Any]:
    """Read the network into RUN/roads (or keep it if done with the same input); return its
    summary (also in stage.json and the manifest)."""
    run = Run(run_dir)
    manifest = run.read_manifest()
    if not Path(net_path).exists():
        raise NetworkError(f"--net {net_path}: no such file or folder")
    fp = fingerprint({"roads": fmt, "version": 1}, *_net_inputs(net_path))
    done = run.stage_done(run.roads_dir, fp) and all(
        made_with(p) == fp for p in (run.road_nodes, run.road_edges)
    )
    if done and (made_with(run.road_turns) == fp or (fmt or guess_format(net_path)) != "sumo"):
        return dict(manifest.get("roads", {}).get("network", {}))
    if done:  # made before turns were recorded: add them, keep the network (and the matching)
        net, _ = largest_component(read_any(net_path, fmt))
        if not np.array_equal(net.edge_id, read_network(run.road_nodes, run.road_edges).edge_id):
            raise RunError(
                f"{run.road_edges} is not {net_path}'s network: run `cabbie roads` again"
            )
        write_turns(net, run.road_turns, fingerprint=fp)
        return dict(manifest.get("roads", {}).get("network", {}))
    run.clear_done(run.roads_dir)
    t0 = time.perf_counter()
    net, cut = largest_component(read_any(net_path, fmt))
    near = _share_near(run, net)
    write_network(net, run.road_nodes, run.road_edges, fingerprint=fp, turns=run.road_turns)
    info = {
        "net": str(net_path),
        "format": fmt,
        "nodes": net.n_nodes,
        "edges": net.n_edges,
        "length_km": float(net.length.sum() / 1000),
        "bounds": list(net.bounds()),
        "components": cut.components,
        "nodes_dropped": cut.nodes_dropped,
        "edges_dropped": cut.edges_dropped,
        "length_dropped_km": cut.length_dropped_m / 1000,
        "speed_tagged_share": float(np.mean(net.speed_source == "tagged")),
        "oneway_share": float(np.mean(net.oneway)),
        "turns": None if net.turns is None else len(net.turns),
        "trip_fixes_near_share": near,
        "seconds": time.perf_counter() - t0,
    }
    run.mark_done(run.roads_dir, fp, stage="roads", **info)
    manifest.setdefault("roads", {})["network"] = info
    manifest["roads"].pop("match", None)  # a new network: any matching was on the old one
    write_json(run.manifest, manifest)
    return info


def _share_near(run: Run, net: RoadNetwork) -> float:
    """Return the share of the run's trip fixes within the network's bounds (NetworkError if
    there are none)."""
    pts = read_parquet(run.points, ["lon", "lat", "trip_id"])
    pts = pts.filter(pc.is_valid(pts["trip_id"]))
    if pts.num_rows == 0:
        raise RunError(f"{run.points}: no fix belongs to a trip; nothing to match")
    lon, lat = pts["lon"].to_numpy(), pts["lat"].to_numpy()
    x0, y0, x1, y1 = net.bounds()
    inside = (
        (lon >= x0 - PAD_DEG)
        & (lon <= x1 + PAD_DEG)
        & (lat >= y0 - PAD_DEG)
        & (lat <= y1 + PAD_DEG)
    )
    if not inside.any():
        raise NetworkError(
            f"the network (lon {x0:.4f}..{x1:.4f}, lat {y0:.4f}..{y1:.4f}) does not overlap any "
            f"of the {len(lon):,} trip fixes of {run.root} (lon {lon.min():.4f}..{lon.max():.4f}, "
            f"lat {lat.min():.4f}..{lat.max():.4f})"
        )
    return float(inside.mean())


def trip_fixes(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (trip ids, start offsets, lon, lat, t UTC s) of the run's trip fixes, by trip and
    time; ``start`` has one entry more than trips."""
    return trip_arrays(read_parquet(run.points, ["trip_id", "ts", "lon", "lat"]))


def trip_arrays(
    pts: pa.Table,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return :func:`trip_fixes`'s arrays of the fixes in ``pts`` (trip_id, ts, lon, lat; any
    order, fixes of no trip ignored)."""
    pts = pts.filter(pc.is_valid(pts["trip_id"]))
    trip = pts["trip_id"].to_numpy()
    t = pts["ts"].cast(pa.int64()).to_numpy() / 1000.0
    order = np.lexsort((t, trip))
    trip, t = trip[order], t[order]
    lon, lat = pts["lon"].to_numpy()[order], pts["lat"].to_numpy()[order]
    ids, start = np.unique(trip, return_index=True)
    return ids, np.r_[start, len(trip)].astype(np.int64), lon, lat, t


def thin(start: np.ndarray, t: np.ndarray, interval_s: float) -> np.ndarray:
    """Return the indices of the fixes kept when each trip is sampled every ``interval_s``: the
    first fix of each ``interval_s`` since the trip's first fix, and its last fix."""
    trip = np.repeat(np.arange(len(start) - 1), np.diff(start))
    since = t - t[start[:-1]][trip]
    bucket = np.floor(since / interval_s + 1e-9).astype(np.int64)
    first = np.r_[True, (trip[1:] != trip[:-1]) | (bucket[1:] != bucket[:-1])]
    last = np.r_[trip[1:] != trip[:-1], True]
    return np.flatnonzero(first | last)


def stored_ms(t: np.ndarray) -> np.ndarray:
    """Return UTC seconds as the milliseconds traversals.parquet stores (and the edge maps are
    made from, read back as ms / 1000): the live edge maps round the same way."""
    return np.round(t * 1000).astype(np.int64)


def _tables(
    net: RoadNetwork, ids: np.ndarray, n_fixes: np.ndarray, res: TripResult
) -> tuple[pa.Table, pa.Table]:
    tr = res.traversals
    trav = pa.table(
        {
            "trip_id": pa.array(ids[tr.trip], pa.int64()),
            "seq": pa.array(tr.seq, pa.int32()),
            "edge": pa.array(tr.edge, pa.int32()),
            "edge_id": pa.array(net.edge_id[tr.edge].astype(str), pa.string()),
            "t_enter": pa.array(stored_ms(tr.t_enter), _MS),
            "t_exit": pa.array(stored_ms(tr.t_exit), _MS),
            "share": tr.share,
            "fixes": pa.array(tr.fixes, pa.int32()),
        },
        schema=TRAVERSALS_SCHEMA,
    )
    status = pa.table(
        {
            "trip_id": pa.array(ids, pa.int64()),
            "status": pa.array(res.status, pa.string()),
            "n_fixes": pa.array(n_fixes, pa.int32()),
            "fixes_matched": pa.array(res.fixes_matched, pa.int32()),
        },
        schema=STATUS_SCHEMA,
    )
    return trav, status


def match_fingerprint(run: Run, cfg: MatchConfig) -> str:
    """Return the match stage's fingerprint (RunError naming a missing input)."""
    for path, made_by in ((run.road_edges, "cabbie roads"), (run.points, "cabbie ingest"),
                          (run.trips, "cabbie ingest"), (run.ttm, "cabbie ingest")):  # fmt: skip
        if not path.is_file():
            raise RunError(f"{path}: missing; run `{made_by}` first")
    settings = {"match": cfg.to_dict(), "fastmm": fastmm.__version__, "version": MATCH_VERSION}
    return fingerprint(settings, run.road_edges, run.points, run.trips)


def match_done(run: Run, fp: str) -> bool:
    """Return whether the match stage is done with fingerprint ``fp`` (its outputs in place)."""
    outputs = (run.traversals, run.match_rejects, run.etm, run.edge_demos)
    return run.stage_done(run.match_dir, fp) and all(made_with(p) == fp for p in outputs)


def match_chunk(
    matcher: Matcher,
    ids: np.ndarray,
    start: np.ndarray,
    lon: np.ndarray,
    lat: np.ndarray,
    t: np.ndarray,
) -> tuple[pa.Table, pa.Table]:
    """Match the trips ``ids`` (fixes ``[start[i], start[i + 1])`` of the arrays, ``start``
    from 0) and return their (traversals, status) tables."""
    lo, hi = start[0], start[-1]
    res = matcher.match_trips(start - lo, lon[lo:hi], lat[lo:hi], t[lo:hi])
    return _tables(matcher.net, ids, np.diff(start), res)


def run_match(
    run_dir: Path, cfg: MatchConfig, *, progress: Progress | None = None
) -> dict[str, Any]:
    """Match every trip of RUN onto RUN/roads (resuming chunks done); write traversals, rejects,
    edge maps and demonstrations; return the summary (also in the manifest)."""
    run = Run(run_dir)
    fp = match_fingerprint(run, cfg)
    if match_done(run, fp):
        return dict(run.read_manifest().get("roads", {}).get("match", {}))
    run.clear_done(run.match_dir)
    net = read_network(run.road_nodes, run.road_edges)
    t0 = time.perf_counter()
    ids, start, lon, lat, t = trip_fixes(run)
    matcher = Matcher(net, cfg, run.match_dir / "ubodt")
    setup_s = time.perf_counter() - t0
    match_s = match_cpu_s = 0.0
    parts: list[Path] = []
    for k, a in enumerate(range(0, len(ids), CHUNK_TRIPS)):
        b = min(a + CHUNK_TRIPS, len(ids))
        part = run.match_dir / f"part-{k:05d}.parquet"
        status_part = run.match_dir / f"status-{k:05d}.parquet"
        parts.append(part)
        if made_with(part) != fp or made_with(status_part) != fp:
            t1, c1 = time.perf_counter(), time.process_time()
            trav, status = match_chunk(matcher, ids[a:b], start[a : b + 1], lon, lat, t)
            match_s += time.perf_counter() - t1
            match_cpu_s += time.process_time() - c1
            write_parquet(trav, part, fingerprint=fp)
            write_parquet(status, status_part, fingerprint=fp)
        if progress:
            progress("trips", b, len(ids))
    status_parts = [p.with_name(p.name.replace("part-", "status-")) for p in parts]
    timings = {"setup_s": setup_s, "match_s": match_s, "match_cpu_s": match_cpu_s}
    summary = finish_match(run, cfg, net, parts, status_parts, fp, timings, since=t0)
    for p in [*parts, *status_parts]:
        p.unlink(missing_ok=True)
    return summary


def finish_match(
    run: Run,
    cfg: MatchConfig,
    net: RoadNetwork,
    parts: list[Path],
    status_parts: list[Path],
    fp: str,
    timings: dict[str, float],
    *,
    since: float,
    **extra: Any,
) -> dict[str, Any]:
    """Write traversals.parquet and match_rejects.parquet from the matched parts (in trip
    order), then the edge maps, demos and accuracy; mark the stage done; return the summary
    (also in the manifest, with ``extra``). ``timings``: setup_s, match_s, match_cpu_s."""
    trav = _concat([pq.read_table(p) for p in parts], TRAVERSALS_SCHEMA)
    status = _concat([pq.read_table(p) for p in status_parts], STATUS_SCHEMA)
    write_parquet(trav, run.traversals, fingerprint=fp)
    rejects = status.filter(pc.not_equal(status["status"], MATCHED))
    write_parquet(rejects, run.match_rejects, fingerprint=fp)
    n_fixes = status["n_fixes"].to_numpy().astype(np.int64)
    summary = _summary(
        status, trav, n_fixes, timings["setup_s"], timings["match_s"], timings["match_cpu_s"]
    )
    summary.update(_maps(run, net, trav, fp))
    if run.truth_routes.exists():
        summary["accuracy"] = truth_accuracy(run, net, trav)
    summary["seconds"] = time.perf_counter() - since
    summary["settings"] = cfg.to_dict()
    summary.update(extra)
    run.mark_done(run.match_dir, fp, stage="match", **summary)
    manifest = run.read_manifest()
    manifest.setdefault("roads", {})["match"] = summary
    write_json(run.manifest, manifest)
    return summary


def _concat(tables: list[pa.Table], schema: pa.Schema) -> pa.Table:
    if not tables:
        return schema.empty_table()
    return pa.concat_tables([t.replace_schema_metadata(None).cast(schema) for t in tables])


def _summary(
    status: pa.Table,
    trav: pa.Table,
    n_fixes: np.ndarray,
    setup_s: float,
    match_s: float,
    cpu_s: float,
) -> dict[str, Any]:
    counts = Counter(status["status"].to_pylist())
    matched = pc.equal(status["status"], MATCHED).to_numpy(zero_copy_only=False)
    fixes = int(n_fixes.sum())
    return {
        "trips": status.num_rows,
        "trips_by_status": {s: int(counts.get(s, 0)) for s in STATUSES},
        "matched_share": float(matched.mean()) if len(matched) else 0.0,
        "fixes": fixes,
        "fixes_in_matched_trips": int(n_fixes[matched].sum()) if len(matched) else 0,
        "fixes_matched": int(pc.sum(status["fixes_matched"]).as_py() or 0),
        "traversals": trav.num_rows,
        "setup_s": setup_s,
        "match_s": match_s,
        "fixes_per_s": fixes / match_s if match_s > 0 else None,
        # Per core: fixes over the CPU time the matching took (the machine may be shared).
        "match_cpu_s": cpu_s,
        "fixes_per_cpu_s": fixes / cpu_s if cpu_s > 0 else None,
    }


def _maps(run: Run, net: RoadNetwork, trav: pa.Table, fp: str) -> dict[str, Any]:
    """Write etm.npz and demos.parquet on the axes of RUN/ttm.npz; return their numbers."""
    axes = TrafficMaps.load(run.ttm)
    edge = trav["edge"].to_numpy().astype(np.int64)
    t_in = trav["t_enter"].cast(pa.int64()).to_numpy() / 1000.0
    t_out = trav["t_exit"].cast(pa.int64()).to_numpy() / 1000.0
    maps = build_etm(edge, t_in, t_out, trav["share"].to_numpy(), net.edge_id, axes)
    maps.save(run.etm, fingerprint=fp)
    trip = trav["trip_id"].to_numpy()
    demos = edge_demos(trip, trav["seq"].to_numpy(), edge, t_in, net.v, axes)
    write_parquet(demos, run.edge_demos, fingerprint=fp)
    out: dict[str, Any] = {
        "etm_coverage": float(np.isfinite(maps.etm).mean()),
        "etm_coverage_by_slot": [round(float(x), 4) for x in maps.coverage_by_slot()],
        "edges_with_data_share": float(np.isfinite(maps.etm).any(axis=(0, 1)).mean()),
        "demos": demos.num_rows,
    }
    if run.truth_etm.exists():
        out["etm_vs_truth"] = etm_vs_truth(maps, EdgeMaps.load(run.truth_etm))
    return out


def etm_vs_truth(gps: EdgeMaps, truth: EdgeMaps) -> dict[str, Any]:
    """Return how the GPS edge maps compare with the truth: coverage, relative error."""
    index = {e: i for i, e in enumerate(truth.edge_id.tolist())}
    cols = np.array([index.get(e, -1) for e in gps.edge_id.tolist()])
    have = cols >= 0
    days = {d: i for i, d in enumerate(truth.day.tolist())}
    rows = np.array([days.get(d, -1) for d in gps.day.tolist()])
    g = gps.etm[rows >= 0][:, :, have].astype(np.float64)
    tr = truth.etm[rows[rows >= 0]][:, :, cols[have]].astype(np.float64)
    both = np.isfinite(g) & np.isfinite(tr) & (tr > 0)
    rel = np.abs(g[both] - tr[both]) / tr[both]
    return {
        "coverage": float(both.mean()) if both.size else 0.0,
        "rel_error_mean": float(rel.mean()) if rel.size else None,
        "rel_error_median": float(np.median(rel)) if rel.size else None,
        "ratio_median": float(np.median(g[both] / tr[both])) if rel.size else None,
    }


def truth_accuracy(run: Run, net: RoadNetwork, trav: pa.Table) -> dict[str, Any]:
    """Return the matching's accuracy against RUN/truth/routes.parquet (see :mod:`accuracy`)."""
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "start", "end"])
    routes = read_parquet(run.truth_routes, made_by="cabbie simulate sumo")
    truth = true_windows(trips, routes)
    got = matched_routes(trav["trip_id"].to_numpy(), trav["edge_id"].to_numpy(zero_copy_only=False))
    length = dict(zip(net.edge_id.tolist(), net.length.tolist(), strict=True))
    return accuracy(got, truth, length)


def write_truth_etm(run_dir: Path, tt: np.ndarray, edge_ids: tuple[str, ...]) -> None:
    """Write RUN/truth/etm.npz from a simulator's tt[day, slot, edge] over ``edge_ids``, in the
    order of RUN/roads/edges.parquet and on the axes of RUN/ttm.npz."""
    run = Run(run_dir)
    axes = TrafficMaps.load(run.truth_ttm)
    net = read_network(run.road_nodes, run.road_edges)
    index = {e: i for i, e in enumerate(edge_ids)}
    cols = np.array([index.get(e, -1) for e in net.edge_id.tolist()])
    etm = np.full((tt.shape[0], tt.shape[1], net.n_edges), np.nan, dtype=np.float32)
    etm[:, :, cols >= 0] = tt[:, :, cols[cols >= 0]]
    EdgeMaps(
        etm=etm,
        count=np.isfinite(etm).astype(np.int32),
        day=axes.day,
        slot_start=axes.slot_start,
        slot_s=axes.slot_s,
        tz=axes.tz,
        edge_id=net.edge_id,
        stat="truth",
    ).save(run.truth_etm)
