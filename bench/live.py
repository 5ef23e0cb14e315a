"""The live service (issue 27): fixes into the live maps, routes while fixes stream in, memory.

Usage: python bench/live.py [--run RUN] [--windows 60,300,1200] [--rate 10000]
                            [--concurrency 8] [--requests 2000] [--workers 0,2,0,2] [--smoke]

On RUN (default: a fresh built-in city, 20x20, 10 days, with an `ha` forecast, a one-epoch
MaxEnt IRL and an untrained Simple-VIN, evaluated) every recorded day's fixes are folded onto
one day (vehicle ids made per day: a fleet N days large), in time order. Then:

1. Ingest, in process, one core: ``LiveState.apply`` on batches of ``w`` seconds of fleet time
   for each ``--windows`` w; fixes/s, and per batch the time from its arrival to its moves
   being in the maps (fix-to-map latency: a fix reaches the maps in the batch that brings
   it), p50 / p99. Baseline in the same run: the batch ingest's own per-vehicle functions
   (``ingest.batch.process_vehicles``) over the same fixes as one batch; the ratio says what
   streaming (re-cleaning a vehicle's open trip with each batch) costs.
2. Routes while ingesting: a real ``cabbie serve --live`` on loopback; ``POST /route`` with
   ``depart`` omitted (now, on the live day) at ``--concurrency``, first with no fixes coming
   (the baseline), then while a feeder posts ``--rate`` fixes/s (Arrow batches of a tenth of
   a second); p50 / p99 of each and the ratio. One round per ``--workers`` entry, in that
   order (A B A B on a shared machine): 0 is one process doing both, N is ``serve --live
   --workers N`` (N route workers, one ingest process); each N's is also given as a ratio
   against the first one-process round's.
3. Memory: the server's RSS at the start, middle and end of that fed day.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import time
import urllib.request
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import itertools
import multiprocessing

import numpy as np

from cabbie.evaluation.job import evaluate
from cabbie.forecast.job import run_forecast
from cabbie.ingest.config import IngestConfig
from cabbie.live.fixes import FixBatch, arrow_ipc
from cabbie.live.replay import recorded_fixes, take
from cabbie.live.state import LiveState
from cabbie.maps import TrafficMaps
from cabbie.maxent.train import train_maxent
from cabbie.run import Run
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.timezone import utc_offsets
from cabbie.vin.train import train
from client import free_port, load, start_server, stop_server

GOAL_FIXES_S = 50_000
GOAL_MAP_P99_S = 1.0
GOAL_ROUTE_P50_MS, GOAL_ROUTE_P99_MS = 10.0, 50.0


def make_run(out: Path, city: CityConfig) -> Path:
    simulate_city(city, out, report=False)
    run_forecast(out, "ha", folds=2)
    train(out, "simple", preset="demo", epochs=0, score_routes=False)
    train_maxent(out, epochs=1)
    evaluate(out, max_cases=100)
    return out


def folded_day(run: Run, maps: TrafficMaps, tz: str) -> tuple[FixBatch, np.datetime64]:
    """Every day's fixes moved onto the run's last day, vehicles renamed per day; time order."""
    f, _ = recorded_fixes(run)
    day_no = np.floor((f.t + utc_offsets(f.t, tz)) / 86400)
    target = maps.day[-1]
    shift = (float((target - np.datetime64("1970-01-01", "D")).astype(np.int64)) - day_no) * 86400
    vehicle = np.array([f"{v}-{int(d)}" for v, d in zip(f.vehicle, day_no, strict=True)], object)
    b = replace(f, t=f.t + shift, vehicle=vehicle)
    return take(b, np.argsort(b.t, kind="stable")), target


def cuts(t: np.ndarray, window_s: float) -> list[tuple[int, int]]:
    edges = np.arange(t[0], t[-1] + window_s, window_s)
    at = [*np.searchsorted(t, edges).tolist(), len(t)]
    return [(a, z) for a, z in itertools.pairwise(at) if z > a]


def ingest(fixes: FixBatch, grid: object, cfg: IngestConfig, windows: list[float]) -> None:
    # The baseline: the whole day as one batch, the batch ingest's functions called once.
    st = LiveState(grid, cfg)  # type: ignore[arg-type]
    st.apply(take(fixes, np.arange(min(1000, len(fixes)))), float(fixes.t.max()))  # warm-up
    t, c = time.perf_counter(), time.process_time()
    one = LiveState(grid, cfg)  # type: ignore[arg-type]
    one.apply(fixes, float(fixes.t.max()))
    one.flush()
    base = len(fixes) / (time.perf_counter() - t)
    base_cpu = len(fixes) / (time.process_time() - c)
    print(
        f"baseline: the whole day in one batch (the ingest's functions once): {base:,.0f} "
        f"fixes/s ({base_cpu:,.0f} per CPU second)"
    )
    for w in windows:
        st = LiveState(grid, cfg)  # type: ignore[arg-type]
        lat, weights = [], []
        t, c = time.perf_counter(), time.process_time()
        for a, z in cuts(fixes.t, w):
            s = time.perf_counter()
            st.apply(take(fixes, np.arange(a, z)), float(fixes.t[z - 1]))
            lat.append(time.perf_counter() - s)
            weights.append(z - a)
        st.flush()
        rate = len(fixes) / (time.perf_counter() - t)
        cpu = len(fixes) / (time.process_time() - c)
        per_fix = np.repeat(lat, weights)
        p50, p99 = np.percentile(per_fix, [50, 99])
        print(
            f"ingest, batches of {w:g} s of fleet time ({len(lat)} batches, "
            f"{len(fixes) / len(lat):,.0f} fixes each): {rate:,.0f} fixes/s ({cpu:,.0f} per "
            f"CPU second); fix-to-map latency p50 {p50 * 1e3:.0f} ms, p99 {p99 * 1e3:.0f} ms "
            f"(goal >= {GOAL_FIXES_S:,} fixes/s, p99 < {GOAL_MAP_P99_S:g} s)"
        )
        print(
            f"ratio live ({w:g} s batches) / one batch: {rate / base:.2f}x wall, "
            f"{cpu / base_cpu:.2f}x CPU"
        )


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def route_bodies(run: Run, n: int, rng: np.random.Generator) -> list[bytes]:
    z = np.load(run.root / "ttm.npz", allow_pickle=False)
    maps = TrafficMaps.load(run.ttm)
    driven = np.isfinite(z["ttm"]).any(axis=(0, 1, 2))
    rows, cols = np.nonzero(driven)
    out = []
    for _ in range(n):
        a, b = rng.choice(len(rows), 2, replace=False)
        lon, lat = maps.grid.cell_center(rows[[a, b]], cols[[a, b]])
        body = {
            "origin": {"lon": float(lon[0]), "lat": float(lat[0])},
            "destination": {"lon": float(lon[1]), "lat": float(lat[1])},
        }
        out.append(json.dumps(body).encode())
    return out


def feed(port: int, fixes: FixBatch, rate: float, marks: dict[str, float], pid: int) -> None:
    """Post ``fixes`` at ``rate`` fixes/s in batches of a tenth of a second; RSS at 0/50/100%."""
    per = max(1, int(rate / 10))
    n = len(fixes)
    start = time.monotonic()
    marks["start"] = tree_rss_mb(pid)
    for k, a in enumerate(range(0, n, per)):
        time.sleep(max(0.0, start + k * 0.1 - time.monotonic()))
        body = arrow_ipc(take(fixes, np.arange(a, min(a + per, n))))
        req = urllib.request.Request(
            f"http://127.0.0.1:{port}/fixes",
            data=body,
            method="POST",
            headers={"Content-Type": "application/vnd.apache.arrow.stream", "Batch-Id": f"b{k}"},
        )
        with urllib.request.urlopen(req, timeout=60) as r:
            r.read()
        if a <= n // 2 < a + per:
            marks["middle"] = tree_rss_mb(pid)
    marks["end"] = tree_rss_mb(pid)
    marks["fed_s"] = time.monotonic() - start


def tree_rss_mb(pid: int) -> float:
    """The RSS of ``pid`` and its children (``--workers``: the supervisor and its processes)."""
    total = rss_mb(pid)
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            total += rss_mb(int(stat.parent.name))
    return total


def serving(run: Path, fixes: FixBatch, args: argparse.Namespace, workers: int) -> dict[str, float]:
    """One serving round: ``workers`` route workers (0: one process); return its figures."""
    shutil.rmtree(run / "live", ignore_errors=True)
    port = free_port()
    more = ["--live", *(["--workers", str(workers)] if workers else [])]
    how = f"{workers} route workers + an ingest process" if workers else "one process"
    print(f"--- serving: {how} (load {os.getloadavg()[0]:.1f})")
    proc = start_server(run, port, run.parent / "live-bench-server.log", *more)
    try:
        # The live day must exist for "now": a first batch, then the unloaded baseline.
        first = max(1, int(args.rate / 10))
        marks: dict[str, float] = {}
        bodies = route_bodies(Run(run), args.requests, np.random.default_rng(7))
        lead = take(fixes, np.arange(min(first * 10, len(fixes))))
        feed(port, lead, args.rate, {}, proc.pid)
        rest = take(fixes, np.arange(len(lead), len(fixes)))
        asyncio.run(load(port, b"/route", bodies[:50], args.concurrency))  # warm-up
        lat0, err0, _ = asyncio.run(load(port, b"/route", bodies, args.concurrency))
        p50a, p99a = np.percentile(np.array(lat0) * 1e3, [50, 99])
        print(
            f"routes now, no fixes coming, concurrency {args.concurrency}: p50 {p50a:.1f} ms, "
            f"p99 {p99a:.1f} ms, errors {err0}"
        )
        # The feeder is a process of its own: in this one it would share the GIL with the
        # route client, and the rate it reaches would measure the client, not the server.
        shared = multiprocessing.Manager().dict()
        feeder = multiprocessing.get_context("fork").Process(
            target=feed, args=(port, rest, args.rate, shared, proc.pid)
        )
        feeder.start()
        lat: list[float] = []
        errors = 0
        while feeder.is_alive():
            part, e, _ = asyncio.run(load(port, b"/route", bodies, args.concurrency))
            lat += part
            errors += e
        feeder.join()
        marks = dict(shared)
        p50, p99 = np.percentile(np.array(lat) * 1e3, [50, 99])
        achieved = len(rest) / marks["fed_s"]
        print(
            f"routes now while ingesting {achieved:,.0f} fixes/s (asked {args.rate:,.0f}), "
            f"concurrency {args.concurrency}: p50 {p50:.1f} ms, p99 {p99:.1f} ms, "
            f"{len(lat)} routes, errors {errors} (goal p50 < {GOAL_ROUTE_P50_MS:g} ms, "
            f"p99 < {GOAL_ROUTE_P99_MS:g} ms)"
        )
        print(f"ratio route p50 ingesting / not: {p50 / p50a:.2f}x")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/live") as r:
            live = json.loads(r.read())
        print(
            f"server RSS ({how}): start {marks['start']:.0f} MB, middle {marks['middle']:.0f} "
            f"MB, end {marks['end']:.0f} MB of the fed day ({live['received']:,} fixes "
            f"received, {live['kept']:,} kept, {live['pending']:,} pending); load "
            f"{os.getloadavg()[0]:.1f}"
        )
        return {"p50_idle": p50a, "p99_idle": p99a, "p50": p50, "p99": p99, "rate": achieved}
    finally:
        stop_server(proc)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", type=Path)
    p.add_argument("--windows", default="60,300,1200")
    p.add_argument("--rate", type=float, default=10_000)
    p.add_argument("--concurrency", type=int, default=8)
    p.add_argument("--requests", type=int, default=2000)
    p.add_argument(
        "--workers",
        default="0,2,0,2",
        help="serving rounds, in this order: route workers of each (0: one process, the "
        "baseline); ratios are against the first 0's",
    )
    p.add_argument("--smoke", action="store_true")
    args = p.parse_args()
    if args.smoke:
        args.windows, args.rate, args.requests, args.workers = "300", 2000.0, 100, "0,2"
    run = args.run
    if run is None:
        run = Path("live-bench-run").resolve()
        if not (run / "report").exists():
            size = (10, 10) if args.smoke else (20, 20)
            trips = 150 if args.smoke else 600
            city = CityConfig(days=10, trips_per_day=trips, grid_size=size)
            make_run(run, city)
    r = Run(run)
    maps = TrafficMaps.load(r.ttm)
    cfg = IngestConfig.from_dict(r.read_manifest()["config"])
    fixes, day = folded_day(r, maps, cfg.tz)
    print(f"load: {os.getloadavg()[0]:.1f} (1 min) on {os.cpu_count()} cores")
    print(f"the fleet: {len(fixes):,} fixes of {len(set(fixes.vehicle)):,} vehicles on {day}")
    if args.windows:
        ingest(fixes, maps.grid, cfg, [float(w) for w in args.windows.split(",")])
    rounds = [(int(w), serving(run, fixes, args, int(w))) for w in args.workers.split(",")]
    base = next((r for w, r in rounds if w == 0), None)
    print("--- routes for now at concurrency", args.concurrency)
    for w, r in rounds:
        how = f"{w} route workers" if w else "one process"
        line = (
            f"{how:>16}: idle p50 {r['p50_idle']:.1f} / p99 {r['p99_idle']:.1f} ms; ingesting "
            f"{r['rate']:,.0f} fixes/s: p50 {r['p50']:.1f} / p99 {r['p99']:.1f} ms"
        )
        if base is not None and w:
            line += (
                f" ({r['p50'] / base['p50']:.2f}x / {r['p99'] / base['p99']:.2f}x one process's)"
            )
        met = (
            r["p50"] < GOAL_ROUTE_P50_MS
            and r["p99"] < GOAL_ROUTE_P99_MS
            and r["rate"] >= 0.95 * args.rate
        )
        print(line + ("; goal met" if met else "; goal not met"))
    print(f"load: {os.getloadavg()[0]:.1f} (1 min) at the end")


if __name__ == "__main__":
    main()
