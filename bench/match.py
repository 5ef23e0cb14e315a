"""Map matching: accuracy on SUMO's true routes at several sampling intervals, and speed against a
second matcher on the same traces.

Usage: python bench/match.py --run RUN [--trips 300] [--intervals 30,60,120,300]
       [--transition fastest|shortest] [--no-second] [--smoke]

RUN is a ``cabbie simulate sumo`` run (it holds RUN/roads and RUN/truth/routes.parquet). A
sample of its trips (seeded) is matched by cabbie's matcher (fastmm) with the fixes thinned to
each interval; length-weighted precision and recall of the matched edges and the share of
trips matched exactly are printed per interval (see ``cabbie.roads.accuracy``). The same sample
at the run's own sampling is then matched by SUMO's ``sumolib.route.mapTrace`` (pure Python,
on the same .net.xml), and the ratio of fixes per CPU second is printed: fastmm / mapTrace
(CPU seconds of this process, so a shared machine slows neither side's figure). On a run
without truth (Cabspotting) only fastmm's speed over all trips is printed.

``--smoke``: a tiny spider city simulated first, 30 trips (seconds; keeps the script working,
not a measurement).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import sumolib

from cabbie.roads.accuracy import accuracy, true_windows
from cabbie.roads.job import thin, trip_fixes
from cabbie.roads.matching import MATCHED, MatchConfig, Matcher
from cabbie.roads.network import read_network
from cabbie.run import Run
from cabbie.simulate.sumo.config import tiny_spider
from cabbie.simulate.sumo.scenario import simulate_sumo

SMOKE = {"days": 1, "fares_per_day": 285}  # over config.TINY_SPIDER


def _sample(ids: np.ndarray, n: int, truth: dict[int, list[str]]) -> np.ndarray:
    """Return up to ``n`` trip rows (seeded) among those with a true route."""
    rows = np.flatnonzero([int(i) in truth for i in ids]) if truth else np.arange(len(ids))
    rng = np.random.default_rng(0)
    return np.sort(rng.choice(rows, size=min(n, len(rows)), replace=False))


def _subset(start: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (new start offsets, fix indices) of the trips ``rows``."""
    idx = np.concatenate([np.arange(start[r], start[r + 1]) for r in rows])
    sizes = np.diff(start)[rows]
    return np.r_[0, np.cumsum(sizes)].astype(np.int64), idx


def _fastmm(
    matcher: Matcher, start: np.ndarray, lon: np.ndarray, lat: np.ndarray, t: np.ndarray,
    ids: np.ndarray,
) -> tuple[dict[int, list[str]], float, int]:  # fmt: skip
    t0 = time.process_time()
    res = matcher.match_trips(start, lon, lat, t)
    wall = time.process_time() - t0
    tr = res.traversals
    got: dict[int, list[str]] = {}
    for k, (status, trip) in enumerate(zip(res.status, ids, strict=True)):
        if status == MATCHED:
            got[int(trip)] = [str(matcher.net.edge_id[e]) for e in tr.edge[tr.trip == k]]
    return got, wall, len(lon)


def _maptrace(
    net_file: Path, start: np.ndarray, lon: np.ndarray, lat: np.ndarray, ids: np.ndarray
) -> tuple[dict[int, list[str]], float]:
    net = sumolib.net.readNet(str(net_file))
    t0 = time.process_time()
    got: dict[int, list[str]] = {}
    for k, trip in enumerate(ids):
        a, b = start[k], start[k + 1]
        trace = [net.convertLonLat2XY(x, y) for x, y in zip(lon[a:b], lat[a:b], strict=True)]
        edges = sumolib.route.mapTrace(trace, net, 80.0, fillGaps=5000.0, vClass="passenger")
        if edges:
            got[int(trip)] = [e.getID() for e in edges]
    return got, time.process_time() - t0


def main() -> None:
    """Run the benchmark (see the module)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path)
    ap.add_argument("--trips", type=int, default=300)
    ap.add_argument("--intervals", default="30,60,120,300")
    ap.add_argument("--transition", help="shortest or fastest (default: MatchConfig's)")
    ap.add_argument("--no-second", action="store_true", help="skip mapTrace (no ratio printed)")
    ap.add_argument("--smoke", action="store_true")
    args = ap.parse_args()
    if args.smoke:
        args.run = Path(tempfile.mkdtemp()) / "run"
        simulate_sumo(tiny_spider(**SMOKE), args.run, say=lambda m: None)
        args.trips = 30
    run = Run(args.run)
    net = read_network(run.road_nodes, run.road_edges)
    ids, start, lon, lat, t = trip_fixes(run)
    truth = {}
    if run.truth_routes.exists():
        truth = true_windows(pq.read_table(run.trips), pq.read_table(run.truth_routes))
    length = dict(zip(net.edge_id.tolist(), net.length.tolist(), strict=True))
    t0 = time.perf_counter()
    cfg = MatchConfig(transition=args.transition) if args.transition else MatchConfig()
    matcher = Matcher(net, cfg, run.match_dir / "ubodt")
    print(f"network: {net.n_edges:,} edges; matcher set up in {time.perf_counter() - t0:.1f} s")
    if not truth:
        _, wall, n = _fastmm(matcher, start, lon, lat, t, ids)
        print(
            f"fastmm: {n:,} fixes of {len(ids):,} trips in {wall:.1f} CPU s: "
            f"{n / wall:,.0f} fixes/s"
        )
        return
    rows = _sample(ids, args.trips, truth)
    s_start, idx = _subset(start, rows)
    s_ids = ids[rows]
    print(f"sample: {len(rows)} trips, {len(idx):,} fixes (median interval "
          f"{np.median(np.diff(t[idx])[np.diff(t[idx]) > 0]):.0f} s)")  # fmt: skip
    base_rate = 0.0
    for interval in (float(x) for x in args.intervals.split(",")):
        keep = thin(s_start, t[idx], interval)
        trip_of = np.repeat(np.arange(len(rows)), np.diff(s_start))[keep]
        k_start = np.r_[0, np.cumsum(np.bincount(trip_of, minlength=len(rows)))].astype(np.int64)
        got, wall, n = _fastmm(matcher, k_start, lon[idx][keep], lat[idx][keep], t[idx][keep],
                               s_ids)  # fmt: skip
        acc = accuracy(got, truth, length)
        rate = n / wall
        base_rate = base_rate or rate
        print(
            f"fastmm at {interval:.0f} s: {len(got)}/{len(rows)} trips matched, precision "
            f"{acc['precision']:.4f}, recall {acc['recall']:.4f}, exact {acc['exact']:.3f}; "
            f"{n:,} fixes in {wall:.2f} CPU s: {rate:,.0f} fixes/s"
        )
    if args.no_second:
        return
    net_file = Path(run.root) / "sumo" / "net" / "net.net.xml"
    got, wall = _maptrace(net_file, s_start, lon[idx], lat[idx], s_ids)
    acc = accuracy(got, truth, length)
    rate = len(idx) / wall
    print(
        f"sumolib mapTrace at the run's sampling: {len(got)}/{len(rows)} trips matched, "
        f"precision {acc['precision']:.4f}, recall {acc['recall']:.4f}, exact "
        f"{acc['exact']:.3f}; {len(idx):,} fixes in {wall:.2f} CPU s: {rate:,.0f} fixes/s"
    )
    print(f"ratio fastmm / mapTrace fixes per CPU second: {base_rate / rate:.1f}x")


if __name__ == "__main__":
    main()
