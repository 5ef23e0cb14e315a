"""How well drivers agree with each other on roads: the ceiling of any router's route match.

Two matched trips of the run (every day: how drivers drive needs no split) are a pair when
they start on the same edge, end on the same edge and depart within ``WINDOW_S`` of each
other (on the same day, or at the same time of day on any day). For each ordered pair (a, b),
PROCAB's route match of a's route against b's (the share of b's distance a's route shares,
``route_match``) and whether it reaches ``MATCH_SHARE``; the means over ordered pairs are the
drivers' agreement. Beside it, every router's mean match on the evaluated test trips that are
in a pair, so routers and drivers are compared on the same trips. Only trips of two edges or
more whose matched route is joined at every junction count (as in the evaluation).
"""

from __future__ import annotations

import itertools
import warnings
from typing import Any

import numpy as np
import pyarrow as pa

from cabbie.maps import TrafficMaps
from cabbie.roads.edgemaps import day_slot
from cabbie.roads.network import RoadNetwork
from cabbie.run import Run, read_parquet
from cabbie.timezone import seconds_of_day

#: Departures at most this far apart (seconds) are "similar".
WINDOW_S = 1200.0
MATCH_SHARE = 0.9


def route_match(
    route: np.ndarray, driver: np.ndarray, length: np.ndarray
) -> tuple[float, float, float]:
    """Return (share of the driver's distance on the route, edge precision, edge recall)."""
    r, d = np.unique(route), np.unique(driver)
    both = np.intersect1d(r, d)
    return (
        float(length[both].sum() / max(length[d].sum(), 1e-9)),
        len(both) / max(len(r), 1),
        len(both) / max(len(d), 1),
    )


def similar_pairs(
    origin: np.ndarray, dest: np.ndarray, day: np.ndarray, t0: np.ndarray, *, same_day: bool
) -> np.ndarray:
    """Return [n, 2]: the ordered pairs (a, b), a != b, of trips with the same origin and
    destination edges departing within ``WINDOW_S`` (on the same day if ``same_day``)."""
    key = origin.astype(np.int64) * (int(dest.max(initial=0)) + 1) + dest
    if same_day:
        key = key * (int(day.max(initial=0)) + 1) + day
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.r_[True, np.diff(key[order]) != 0, True])
    out = []
    for lo, hi in itertools.pairwise(bounds):
        if hi - lo < 2:
            continue
        idx = order[lo:hi]
        near = np.abs(t0[idx][:, None] - t0[idx][None, :]) <= WINDOW_S
        np.fill_diagonal(near, False)
        a, b = np.nonzero(near)
        out.append(np.stack([idx[a], idx[b]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2), dtype=np.int64)


def matched_routes(run: Run, net: RoadNetwork, maps: TrafficMaps) -> dict[str, Any]:
    """Return every matched trip of two edges or more with a joined route: trip ids, routes,
    origin and destination edges, departure (the first edge's exit) day and time of day."""
    cols = ["trip_id", "seq", "edge", "t_exit"]
    t = read_parquet(run.traversals, cols, made_by="cabbie match").sort_by(
        [("trip_id", "ascending"), ("seq", "ascending")]
    )
    tid, edge = t["trip_id"].to_numpy(), t["edge"].to_numpy().astype(np.int64)
    t_exit = t["t_exit"].cast(pa.int64()).to_numpy() / 1000.0
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]]) if len(tid) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(tid)]
    routes = [edge[a:b] for a, b in zip(starts, ends, strict=True)]
    ok = np.array([len(p) >= 2 and bool((net.v[p[:-1]] == net.u[p[1:]]).all()) for p in routes])
    day, _, inside = day_slot(t_exit[starts], maps)
    keep = np.flatnonzero(ok & inside) if len(starts) else np.zeros(0, int)
    return {
        "trip_id": tid[starts][keep],
        "routes": [routes[i] for i in keep],
        "origin": edge[starts][keep],
        "dest": edge[ends - 1][keep],
        "day": day[keep],
        "t0": seconds_of_day(t_exit[starts][keep], maps.tz),
    }


def driver_agreement(
    run: Run,
    net: RoadNetwork,
    maps: TrafficMaps,
    case_trips: np.ndarray,
    router_match: dict[str, np.ndarray],
) -> dict[str, Any]:
    """Return the drivers' agreement (the module's rule) on the same day and on any day, each
    with the routers' mean match (``router_match``: method -> match per case, the cases'
    trips ``case_trips``) on the cases in a pair."""
    r = matched_routes(run, net, maps)
    out: dict[str, Any] = {"window_s": WINDOW_S, "trips": len(r["trip_id"])}
    for kind in ("same_day", "any_day"):
        pairs = similar_pairs(
            r["origin"], r["dest"], r["day"], r["t0"], same_day=kind == "same_day"
        )
        m = np.array([route_match(r["routes"][a], r["routes"][b], net.length)[0] for a, b in pairs])
        trips = np.unique(pairs)
        cases = np.isin(case_trips, r["trip_id"][trips])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a router with no match there
            out[kind] = {
                "pairs": len(pairs),
                "trips": len(trips),
                "od_pairs": len({(int(r["origin"][a]), int(r["dest"][a])) for a in trips}),
                "match": float(m.mean()) if len(m) else float("nan"),
                "match90": float((m >= MATCH_SHARE).mean()) if len(m) else float("nan"),
                "cases": int(cases.sum()),
                "routers": {k: float(np.nanmean(v[cases])) for k, v in router_match.items()},
            }
    return out
