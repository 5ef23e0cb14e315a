"""Live edge maps on a road run (issue 27 on roads): fixes into the live edge maps, routes for now.

Usage: python bench/live_roads.py --run RUN [--day I] [--windows 60,300] [--rounds 2]
                                  [--requests 300] [--smoke]

RUN is a road run (RUN/roads matched: ``cabbie simulate sumo`` then ``cabbie match``). One
recorded day's fixes (``--day``, default the last) are cut into batches of ``w`` seconds of
fleet time for each ``--windows`` w and applied in process, on one core:

1. Baseline: the grid's live state alone (``LiveState.apply``: cleaning, trips, grid moves).
2. Candidate: the live road state (``LiveRoads.apply``: the same, plus each completed trip
   matched by ``cabbie match``'s matcher), then the maps read after every batch (the live
   day's edge maps and the last 5 minutes: the open trips matched provisionally), as the
   service does after a batch (it does so at most once a second; here after every batch, the
   worst case). Fix-to-map latency: a batch's apply and read, p50 / p99. Then the same state
   with its maps never read: the completed trips' matching alone.

Baseline and candidate alternate (A B A B, ``--rounds``), with the load average beside each;
fixes/s by wall and by CPU time of this process. Also printed: the batch matcher's own rate on
the same day's trips (``Matcher.match_trips``, fixes per CPU s), whether the live maps equal
etm.npz's day after the day (they must), and, on a copy of RUN in a temporary folder, a
``LiveRoadService`` (journal included) fed half the day, then ``--requests`` routes for now
(``POST /route``'s call in process, Dijkstra) against the same routes on a recorded day.

``--smoke``: a tiny SUMO spider simulated and matched first (seconds; keeps the script working,
not a measurement).
"""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.ingest.config import IngestConfig
from cabbie.known import road_network
from cabbie.live.fixes import FixBatch
from cabbie.live.replay import day_fixes, recorded_fixes, take
from cabbie.live.roads import LiveRoads, match_settings
from cabbie.live.state import LiveState
from cabbie.maps import TrafficMaps
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.roads.job import run_match, trip_arrays
from cabbie.roads.matching import MatchConfig, Matcher
from cabbie.run import Run, read_parquet
from cabbie.serve.roads import LiveRoadService, load_road_service
from cabbie.serve.schemas import RouteRequest

SMOKE = {"days": 10, "fares_per_day": 60, "incidents_per_day": 1.0}


def batches(f: FixBatch, window: float) -> list[FixBatch]:
    edges = np.arange(float(f.t[0]), float(f.t[-1]) + window, window)
    cuts = [*np.searchsorted(f.t, edges).tolist(), len(f)]
    return [take(f, np.arange(a, b)) for a, b in itertools.pairwise(cuts) if b > a]


def load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def timed_pass(
    st: LiveState | LiveRoads, parts: list[FixBatch], day: np.datetime64 | None
) -> dict[str, Any]:
    """Apply ``parts`` to ``st`` (reading the edge maps of ``day`` after each); timings."""
    lat, wall0, cpu0 = [], time.perf_counter(), time.process_time()
    for b in parts:
        t = time.perf_counter()
        st.apply(b, float(b.t[-1]) + 1.0)
        if isinstance(st, LiveRoads) and day is not None:
            st.day_maps(day)
            st.recent_map()
        lat.append(time.perf_counter() - t)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    n = sum(len(b) for b in parts)
    return {
        "state": st,
        "fixes_s": n / wall,
        "fixes_cpu_s": n / cpu,
        "p50_ms": float(np.percentile(lat, 50) * 1e3),
        "p99_ms": float(np.percentile(lat, 99) * 1e3),
        "wall": wall,
        "cpu": cpu,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path)
    ap.add_argument("--day", type=int, default=-1)
    ap.add_argument("--windows", default="60,300")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--smoke", action="store_true")
    args = ap.parse_args()
    if args.smoke:
        from cabbie.simulate.sumo import scenario
        from cabbie.simulate.sumo.config import tiny_spider

        args.run = Path(tempfile.mkdtemp()) / "run"
        scenario.simulate_sumo(tiny_spider(**SMOKE), args.run, say=lambda m: None)
        Run(args.run).split(SMOKE["days"])
        run_match(args.run, MatchConfig())
        args.windows, args.rounds, args.requests = "60", 1, 20
    if args.run is None:
        ap.error("--run RUN (a matched road run) or --smoke")
    run = Run(args.run)
    net, axes = road_network(run), TrafficMaps.load(run.ttm)
    cfg = IngestConfig.from_dict(run.read_manifest()["config"])
    etm = EdgeMaps.load(run.etm)
    d = args.day % len(axes.day)
    day = axes.day[d].astype(object)
    fixes = day_fixes(recorded_fixes(run)[0], day, axes.tz)
    matcher = Matcher(net, match_settings(run), run.match_dir / "ubodt")
    print(f"run {run.root}: {net.n_edges} edges; day {day}: {len(fixes):,} fixes of "
          f"{len(set(fixes.vehicle.tolist()))} vehicles")  # fmt: skip

    # The batch matcher on the same day's trips (cabbie match's call).
    pts = read_parquet(run.points, ["trip_id", "ts", "lon", "lat"])
    trips = read_parquet(run.trips, ["trip_id", "day"])
    ids = trips["trip_id"].to_numpy()[
        pc.equal(trips["day"], pa.scalar(day, pa.date32())).to_numpy(zero_copy_only=False)
    ]
    pts = pts.filter(pc.is_in(pts["trip_id"], pa.array(ids)))
    _, start, lon, lat, t = trip_arrays(pts)
    c = time.process_time()
    matcher.match_trips(start, lon, lat, t)
    batch_rate = (start[-1]) / (time.process_time() - c)
    print(f"batch matcher (cabbie match) on the day's {len(start) - 1:,} trips: "
          f"{batch_rate:,.0f} fixes per CPU s (load {load()})")  # fmt: skip

    ratio_line = ""
    for w in [float(x) for x in args.windows.split(",")]:
        parts = batches(fixes, w)
        size = len(fixes) / len(parts)
        for r in range(args.rounds):
            a = timed_pass(LiveState(axes.grid, cfg), parts, None)
            la = load()
            b = timed_pass(LiveRoads(axes.grid, cfg, matcher, etm), parts, np.datetime64(day))
            lb = load()
            print(f"{w:.0f} s batches ({size:,.0f} fixes), round {r + 1}: grid live state "
                  f"{a['fixes_s']:,.0f} fixes/s ({a['fixes_cpu_s']:,.0f} /CPU s; p99 "
                  f"{a['p99_ms']:.1f} ms; load {la}) | live edge maps {b['fixes_s']:,.0f} "
                  f"fixes/s ({b['fixes_cpu_s']:,.0f} /CPU s; fix-to-map p50 {b['p50_ms']:.1f} "
                  f"ms, p99 {b['p99_ms']:.1f} ms; load {lb})")  # fmt: skip
            st: LiveRoads = b["state"]
            s = st.summary()["roads"]
            n_tr = f"{s['trips_matched']:,} trips matched, {s['traversals']:,} traversals"
            print(f"  matching: {st.match_cpu_s:.2f} CPU s of {b['cpu']:.2f} ({n_tr})")
            c = timed_pass(LiveRoads(axes.grid, cfg, matcher, etm), parts, None)
            cm = c["state"].match_cpu_s
            print(f"  the same, maps never read (trips matched as they complete, none open): "
                  f"{c['fixes_s']:,.0f} fixes/s ({c['fixes_cpu_s']:,.0f} /CPU s; matching "
                  f"{cm:.2f} CPU s of {c['cpu']:.2f}; load {load()})")  # fmt: skip
            if not ratio_line:
                ratio_line = (
                    f"ratio live roads ({w:.0f} s batches) / grid live: "
                    f"{b['fixes_s'] / a['fixes_s']:.2f}x wall, "
                    f"{b['fixes_cpu_s'] / a['fixes_cpu_s']:.2f}x CPU"
                )
        st.flush()
        mean, count = st.day_maps(np.datetime64(day))
        equal = np.array_equal(count, etm.count[d]) and np.allclose(
            mean, etm.etm[d], rtol=1e-6, equal_nan=True
        )
        print(f"  after the day: live edge maps equal etm.npz's day: {equal} "
              f"({int(count.sum()):,} traversals counted)")  # fmt: skip

    # The service: journal, snapshot, routes for now.
    tmp = Path(tempfile.mkdtemp()) / "run"
    shutil.copytree(run.root, tmp, ignore=shutil.ignore_patterns("live", "sumo", "loop"))
    road = load_road_service(tmp)
    live = LiveRoadService(road)
    half = take(fixes, np.flatnonzero(fixes.t < fixes.t[0] + (fixes.t[-1] - fixes.t[0]) / 2))
    post = []
    for k, b in enumerate(batches(half, 60.0)):
        t0 = time.perf_counter()
        live.post(f"b{k}", b)
        post.append(time.perf_counter() - t0)
    print(f"service: POST /fixes of 60 s batches (journal, apply, maps for routes): p50 "
          f"{np.percentile(post, 50) * 1e3:.1f} ms, p99 {np.percentile(post, 99) * 1e3:.1f} ms "
          f"(load {load()})")  # fmt: skip
    rng = np.random.default_rng(0)
    mid = (net.offset[:-1] + np.diff(net.offset) // 2).astype(np.int64)

    def request(depart: str | None) -> RouteRequest:
        o, dd = rng.choice(net.n_edges, 2, replace=False)
        pt = [{"lon": float(net.shape_lon[mid[e]]), "lat": float(net.shape_lat[mid[e]])}
              for e in (o, dd)]  # fmt: skip
        body = {"origin": pt[0], "destination": pt[1], "method": "dijkstra"}
        return RouteRequest.model_validate(body if depart is None else {**body, "depart": depart})

    other = axes.day[(d + 1) % len(axes.day)]
    mid_s = int(axes.slot_start[len(axes.slot_start) // 2]) + 600
    at = f"{other}T{mid_s // 3600:02d}:{mid_s % 3600 // 60:02d}:00"
    lat_now, lat_rec = [], []
    for _ in range(args.requests):
        for out, req, call in (
            (lat_now, request(None), live.route),
            (lat_rec, request(at), live.route),
        ):  # fmt: skip
            t0 = time.perf_counter()
            try:
                call(req)
            except Exception:  # a pair no route joins, a time outside the hours: not timed
                continue
            out.append(time.perf_counter() - t0)
    p = {k: np.percentile(v, [50, 99]) * 1e3 for k, v in (("now", lat_now), ("rec", lat_rec))}
    print(f"routes in process (Dijkstra, {len(lat_now)} / {len(lat_rec)}): for now on the live "
          f"day p50 {p['now'][0]:.2f} ms, p99 {p['now'][1]:.2f} ms; on a recorded day p50 "
          f"{p['rec'][0]:.2f} ms, p99 {p['rec'][1]:.2f} ms (load {load()})")  # fmt: skip
    print(ratio_line)
    shutil.rmtree(tmp.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
