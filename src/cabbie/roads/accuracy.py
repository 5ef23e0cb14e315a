"""Map-matching accuracy against a simulator's true routes (RUN/truth/routes.parquet).

Each ingested trip is paired with the fare of the same taxi whose time overlaps it most; the
fare's driven edges are cut to the trip's time window (from its first to its last fix: an edge
counts if the taxi was on it at some time in the window), since no matcher can see what was
driven before the first fix or after the last. Over all matched trips, length-weighted:

- precision: length of matched edges that the fare drove / length of matched edges;
- recall: length of the fare's edges (in the window) that were matched / their length;
- exact: the share of trips whose matched edge sequence is the true one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa


def true_windows(trips: pa.Table, routes: pa.Table) -> dict[int, list[str]]:
    """Return, per trip_id, the true edges driven between its first and last fix."""
    by_vehicle: dict[str, list[tuple[float, float, list[str], list[float]]]] = {}
    for v, dep, arr, edges, exits in zip(
        routes["vehicle_id"].to_pylist(),
        routes["depart"].cast(pa.int64()).to_pylist(),
        routes["arrive"].cast(pa.int64()).to_pylist(),
        routes["edges"].to_pylist(),
        routes["exit_times"].cast(pa.list_(pa.int64())).to_pylist(),
        strict=True,
    ):
        by_vehicle.setdefault(str(v), []).append(
            (dep / 1e3, arr / 1e3, edges, [x / 1e3 for x in exits])
        )
    out: dict[int, list[str]] = {}
    for trip, v, start, end in zip(
        trips["trip_id"].to_pylist(),
        trips["vehicle_id"].to_pylist(),
        trips["start"].cast(pa.int64()).to_pylist(),
        trips["end"].cast(pa.int64()).to_pylist(),
        strict=True,
    ):
        s, e = start / 1e3, end / 1e3
        best, overlap = None, 0.0
        for fare in by_vehicle.get(str(v), []):
            o = min(e, fare[1]) - max(s, fare[0])
            if o > overlap:
                best, overlap = fare, o
        if best is None:
            continue
        dep, _, edges, exits = best
        enter = [dep, *exits[:-1]]
        out[int(trip)] = [
            edge for edge, a, b in zip(edges, enter, exits, strict=True) if b >= s and a <= e
        ]
    return out


def accuracy(
    matched: dict[int, list[str]], truth: dict[int, list[str]], length: dict[str, float]
) -> dict[str, Any]:
    """Return length-weighted precision and recall and the exact share over the trips in both
    ``matched`` (trip -> matched edge ids in order) and ``truth`` (trip -> true edge ids)."""
    hit_m = tot_m = hit_t = tot_t = 0.0
    exact = n = 0
    for trip, got in matched.items():
        want = truth.get(trip)
        if not want:
            continue
        n += 1
        g, w = set(got), set(want)
        tot_m += sum(length.get(x, 0.0) for x in got)
        hit_m += sum(length.get(x, 0.0) for x in got if x in w)
        tot_t += sum(length.get(x, 0.0) for x in want)
        hit_t += sum(length.get(x, 0.0) for x in want if x in g)
        exact += got == want
    return {
        "trips": n,
        "precision": hit_m / tot_m if tot_m else None,
        "recall": hit_t / tot_t if tot_t else None,
        "exact": exact / n if n else None,
        "trips_with_truth": len(truth),
    }


def matched_routes(trip_id: np.ndarray, edge_id: np.ndarray) -> dict[int, list[str]]:
    """Return trip -> edge ids in order from traversal columns (rows in trip and seq order)."""
    out: dict[int, list[str]] = {}
    if len(trip_id) == 0:
        return out
    cut = np.flatnonzero(np.diff(trip_id)) + 1
    for ids, edges in zip(np.split(trip_id, cut), np.split(edge_id, cut), strict=True):
        out[int(ids[0])] = [str(x) for x in edges]
    return out
