"""GeoJSON of a run's road network with its edge speeds, and of matched routes (for QGIS and
kepler.gl): RUN/roads/edges.geojson and RUN/roads/routes.geojson.

Each edge is a LineString (its shape) with its id, class, speed limit and, from the edge maps,
the mean GPS speed over every day and slot with data (length / mean traverse time, m/s; null
without data) and the number of traversals behind it; with a simulator's truth, the true mean
speed beside it. Each matched trip is a LineString along its edges' shapes, with the trip id,
the edge ids driven and its matched length.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from cabbie.roads.edgemaps import EdgeMaps
from cabbie.roads.network import RoadNetwork, read_network
from cabbie.run import Run, atomic_path


def _coords(net: RoadNetwork, e: int) -> list[list[float]]:
    a, b = net.offset[e], net.offset[e + 1]
    return [[round(float(x), 7), round(float(y), 7)] for x, y in
            zip(net.shape_lon[a:b], net.shape_lat[a:b], strict=True)]  # fmt: skip


def _mean_speed(net: RoadNetwork, maps: EdgeMaps) -> tuple[np.ndarray, np.ndarray]:
    """Return per edge the mean speed over the entries with data (NaN without) and the
    traversals behind it."""
    with np.errstate(invalid="ignore"):
        seconds = np.nanmean(np.where(np.isfinite(maps.etm), maps.etm, np.nan), axis=(0, 1))
    seconds = np.asarray(seconds, dtype=np.float64)
    return net.length / seconds, maps.count.sum(axis=(0, 1))


def _write(path: Path, features: list[dict[str, Any]]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({"type": "FeatureCollection", "features": features}))


def export_geojson(run_dir: Path, *, max_routes: int = 1000) -> dict[str, Any]:
    """Write edges.geojson (every edge) and routes.geojson (the first ``max_routes`` matched
    trips) into RUN/roads; return their paths and counts."""
    run = Run(run_dir)
    net = read_network(run.road_nodes, run.road_edges)
    speed = count = truth = None
    if run.etm.exists():
        speed, count = _mean_speed(net, EdgeMaps.load(run.etm))
    if run.truth_etm.exists():
        truth, _ = _mean_speed(net, EdgeMaps.load(run.truth_etm))

    def value(arr: np.ndarray | None, e: int) -> float | None:
        if arr is None or not np.isfinite(arr[e]):
            return None
        return round(float(arr[e]), 3)

    edges = [
        {
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": _coords(net, e)},
            "properties": {
                "edge_id": str(net.edge_id[e]),
                "road_class": str(net.road_class[e]),
                "name": str(net.name[e]),
                "length_m": round(float(net.length[e]), 2),
                "speed_limit_mps": round(float(net.speed[e]), 3),
                "gps_speed_mps": value(speed, e),
                "traversals": int(count[e]) if count is not None else 0,
                "true_speed_mps": value(truth, e),
            },
        }
        for e in range(net.n_edges)
    ]
    out = {"edges": str(run.roads_dir / "edges.geojson"), "edge_features": len(edges)}
    _write(run.roads_dir / "edges.geojson", edges)
    routes: list[dict[str, Any]] = []
    if run.traversals.exists():
        trav = pq.read_table(run.traversals, columns=["trip_id", "edge"])
        trip, edge = trav["trip_id"].to_numpy(), trav["edge"].to_numpy().astype(np.int64)
        cut = np.flatnonzero(np.diff(trip)) + 1
        for ids, path in list(zip(np.split(trip, cut), np.split(edge, cut), strict=True))[
            :max_routes
        ]:
            if not len(ids):
                continue
            line: list[list[float]] = []
            for e in path:
                pts = _coords(net, int(e))
                line += pts[1:] if line and line[-1] == pts[0] else pts
            routes.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "LineString", "coordinates": line},
                    "properties": {
                        "trip_id": int(ids[0]),
                        "edges": [str(net.edge_id[e]) for e in path],
                        "length_m": round(float(net.length[path].sum()), 1),
                    },
                }
            )
    _write(run.roads_dir / "routes.geojson", routes)
    out.update({"routes": str(run.roads_dir / "routes.geojson"), "route_features": len(routes)})
    return out
