"""Serving: a bounded load test of `cabbie serve` on loopback, against in-process planning.

Usage: python bench/serve.py [--run RUN] [--requests 5000] [--concurrency 1,8,32]
                             [--batches 50] [--batch-size 1000] [--method M] [--smoke]

On RUN (default: a fresh built-in city, 20x20, 10 days, with an `ha` forecast, a one-epoch
MaxEnt IRL and an untrained Simple-VIN, evaluated so the report names the default method):
- starts a real server (`cabbie serve`, uvicorn, one process, torch threads 1) on 127.0.0.1;
- sends ``--requests`` POST /route requests (random origin and destination among the driven
  cells, random departure on a test day) at each concurrency over keep-alive connections (a
  raw HTTP/1.1 client on asyncio, so the client costs little of the two cores); prints p50 /
  p99 latency (end to end, measured by the client), requests/s, errors (anything but 200, or
  a broken connection) and the CPU time per request of the server and of the client (Linux:
  from /proc; what the two cores are spent on);
- sends ``--batches`` POST /routes batches of ``--batch-size`` pairs, one at a time; prints
  routes/s, p50 / p99 per batch and errors;
- the baseline, in the same run: the same requests answered in process by the same service
  (``Service.route`` / ``Service.routes`` on the parsed request: planning, timing and GeoJSON
  without HTTP), one at a time; the ratios say what HTTP, JSON and queueing cost.
The client shares the machine with the server: on two cores, concurrency above two measures
queueing as much as the server.

- the load test (issue 29): /health p50 / p99 / max, asked every 10 ms, first with nothing
  else running (the baseline, same run) and then while one ``--load-pairs`` batch (default
  10,000) of Dijkstra, of the oracle and of ``--method`` is planned (``--load-repeats`` such
  batches one after another, for more /health samples); then the server's peak
  memory (RSS, sampled every 20 ms from /proc) while 4 such batches of ``--method`` are sent
  at once, and while 6 are (the admission queue holds 4: the others get 503 + Retry-After);
  every status is counted (any 5xx but those 503s is an error).

``--smoke``: a 10x10 city, 200 requests at concurrency 1 and 4, 3 batches of 100, load
batches of 1,000 (seconds; for the test that keeps this script working, not a measurement).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import tempfile
import time
from dataclasses import dataclass
from datetime import date
from pathlib import Path

import numpy as np

from cabbie.evaluation.job import evaluate
from cabbie.forecast.job import run_forecast
from cabbie.maxent.train import train_maxent
from cabbie.run import HISTORY_DAYS, Run
from cabbie.serve.schemas import RouteRequest, RoutesRequest
from cabbie.serve.service import Service, load_service
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.vin.train import train
from client import free_port, get, load, post, start_server, stats, stop_server

#: The fewest days the day split accepts: m history days + 1 fit, 2 validation and 3 test days.
CITY_DAYS = HISTORY_DAYS + 6
#: The goal of issue 14 on the two-core machine.
GOAL_P50_MS, GOAL_P99_MS, GOAL_BATCH_RPS = 10.0, 50.0, 5000.0
#: The goal of issue 29: /health p99 while a 10,000-pair batch is planned.
GOAL_HEALTH_P99_MS = 50.0


@dataclass(frozen=True)
class Sizes:
    """What one bench run measures."""

    city: CityConfig
    requests: int
    concurrency: tuple[int, ...]
    batches: int
    batch_size: int
    baseline: int  # requests answered in process for the baseline
    load_pairs: int  # pairs of each batch of the load test


FULL = Sizes(CityConfig(days=CITY_DAYS, trips_per_day=1500, grid_size=(20, 20)),
             5000, (1, 8, 32), 50, 1000, 2000, 10_000)  # fmt: skip
SMOKE = Sizes(CityConfig(days=CITY_DAYS, trips_per_day=250, grid_size=(10, 10)),
              200, (1, 4), 3, 100, 100, 1000)  # fmt: skip


def make_run(out: Path, city: CityConfig) -> Path:
    """Return a fresh trained and evaluated built-in city in ``out``."""
    simulate_city(city, out, report=False)
    run_forecast(out, "ha", folds=2)
    train(out, "simple", preset="demo", epochs=0, score_routes=False)
    train_maxent(out, epochs=1)
    evaluate(out, max_cases=200)
    return out


def requests(s: Service, n: int, rng: np.random.Generator) -> list[dict[str, object]]:
    """Return ``n`` route requests: random driven cells, random times on the test days."""
    rows, cols = np.nonzero(s.usable)
    test = [s.maps.day[i] for i in s.run.split(len(s.maps.day)).test]
    first, last = float(s.maps.slot_start[0]), float(s.maps.slot_start[-1]) + s.maps.slot_s
    out: list[dict[str, object]] = []
    while len(out) < n:
        a, b = rng.choice(len(rows), 2, replace=False)
        t = int(rng.uniform(first, last - 60))
        lon, lat = s.grid.cell_center(rows[[a, b]], cols[[a, b]])
        day = date.fromisoformat(str(test[rng.integers(len(test))]))
        out.append(
            {
                "origin": {"lon": float(lon[0]), "lat": float(lat[0])},
                "destination": {"lon": float(lon[1]), "lat": float(lat[1])},
                "depart": f"{day}T{t // 3600:02d}:{t % 3600 // 60:02d}:{t % 60:02d}",
            }
        )
    return out


async def _batches_and_health(
    port: int, bodies: list[bytes], pid: int, one_by_one: bool = False
) -> tuple[list[float], list[int], float, int]:
    """Send ``bodies`` to /routes at once (one connection each; ``one_by_one``: each after the
    last one's answer) while /health is asked every 10 ms and the server's RSS sampled every
    20 ms; return (/health latencies, batch statuses, batch wall, peak RSS in bytes). No
    bodies: /health alone for 1 s (the baseline)."""
    done = asyncio.Event()
    peak = 0

    async def batch(body: bytes) -> int:
        reader, writer = await asyncio.open_connection("127.0.0.1", port, limit=2**26)
        try:
            return await post(reader, writer, b"/routes", body)
        finally:
            writer.close()

    async def health() -> list[float]:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        out: list[float] = []
        try:
            while not done.is_set():
                t = time.perf_counter()
                await get(reader, writer, b"/health")
                out.append(time.perf_counter() - t)
                await asyncio.sleep(0.01)
        finally:
            writer.close()
        return out

    async def memory() -> None:
        nonlocal peak
        while not done.is_set():
            peak = max(peak, rss(pid))
            await asyncio.sleep(0.02)

    asked, sampled = asyncio.create_task(health()), asyncio.create_task(memory())
    t0 = time.perf_counter()
    if bodies and one_by_one:
        statuses = [await batch(b) for b in bodies]
    elif bodies:
        statuses = list(await asyncio.gather(*(batch(b) for b in bodies)))
    else:
        statuses = []
        await asyncio.sleep(1.0)
    wall = time.perf_counter() - t0
    done.set()
    lat = await asked
    await sampled
    return lat, statuses, wall, peak


def rss(pid: int) -> int:
    """Return the resident memory of process ``pid`` in bytes (0 without /proc)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def load_test(port: int, pid: int, service: Service, method: str, n: int, repeats: int = 1) -> bool:
    """Run the load test (see the module doc); print its lines; return whether any request
    got a 5xx other than the admission's 503."""
    rng = np.random.default_rng(7)
    pairs = requests(service, n, rng)

    def body(m: str) -> bytes:
        return json.dumps(
            {"pairs": [{**p, "depart": None} for p in pairs], "depart": pairs[0]["depart"],
             "method": m}
        ).encode()  # fmt: skip

    bad = False
    lat, _, _, _ = asyncio.run(_batches_and_health(port, [], pid))
    h50, h99 = stats(lat)
    print(f"/health alone: p50 {h50:.1f} ms, p99 {h99:.1f} ms, max {max(lat) * 1000:.1f} ms")
    for m in dict.fromkeys(["dijkstra", "td-oracle", method]):
        if m not in service.methods:
            continue
        lat, st, wall, _ = asyncio.run(_batches_and_health(port, [body(m)] * repeats, pid, True))
        p50, p99 = stats(lat)
        runs = f"{repeats} x " if repeats > 1 else "a "
        print(
            f"/health during {runs}{n:,}-pair {m} batch ({wall:.1f} s, status {st[0]}): p50 "
            f"{p50:.1f} ms, p99 {p99:.1f} ms, max {max(lat) * 1000:.1f} ms, {len(lat)} asked; "
            f"ratio p99 / alone {p99 / h99:.1f}x"
        )
        bad |= any(s >= 500 for s in st)
    for k in (4, 6):
        before = rss(pid)
        lat, st, wall, peak = asyncio.run(_batches_and_health(port, [body(method)] * k, pid))
        counts = {s: st.count(s) for s in sorted(set(st))}
        p50, p99 = stats(lat)
        print(
            f"{k} concurrent {n:,}-pair {method} batches ({wall:.1f} s): statuses {counts}; "
            f"server RSS {before / 2**20:.0f} MB before, peak {peak / 2**20:.0f} MB "
            f"(+{(peak - before) / 2**20:.0f} MB); /health p99 {p99:.1f} ms"
        )
        bad |= any(s >= 500 and s != 503 for s in st)
    print(f"goal: /health p99 < {GOAL_HEALTH_P99_MS:g} ms during a batch; no 5xx but 503s")
    return bad


def cpu_s(pid: int) -> float:
    """Return the CPU seconds (user + system) process ``pid`` has used; NaN without /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def own_cpu_s() -> float:
    """Return the CPU seconds (user + system) this process has used."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a trained run (default: a fresh built-in city)")
    ap.add_argument("--requests", type=int, help="POST /route requests per concurrency")
    ap.add_argument("--concurrency", help="comma-separated, e.g. 1,8,32")
    ap.add_argument("--batches", type=int, help="POST /routes batches")
    ap.add_argument("--batch-size", type=int, help="pairs per batch (at most 10,000)")
    ap.add_argument("--method", help="the method asked for (default: the run's default)")
    ap.add_argument("--load-pairs", type=int, help="pairs of each load-test batch")
    ap.add_argument(
        "--load-repeats", type=int, default=1, help="batches per method, one after another"
    )
    ap.add_argument("--no-load", action="store_true", help="skip the load test")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: check the script runs")
    args = ap.parse_args()
    sz = SMOKE if args.smoke else FULL
    n = args.requests or sz.requests
    levels = tuple(int(c) for c in args.concurrency.split(",")) if args.concurrency else None
    levels = levels or sz.concurrency
    n_batches, batch_size = args.batches or sz.batches, args.batch_size or sz.batch_size
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(prefix="cabbie-bench-serve-") as tmp:
        if args.run is None:
            t = time.perf_counter()
            run = make_run(Path(tmp) / "city", sz.city)
            print(f"built a {sz.city.grid_size} city run in {time.perf_counter() - t:.0f} s")
        else:
            run = args.run
        service = load_service(Run(run), threads=1)
        method = args.method or service.default
        reqs = [r | {"method": method} for r in requests(service, n, rng)]
        bodies = [json.dumps(r).encode() for r in reqs]
        pairs = requests(service, n_batches * batch_size, rng)
        batches = [
            json.dumps(
                {
                    "pairs": [{**p, "depart": None} for p in pairs[i : i + batch_size]],
                    "depart": pairs[i]["depart"],
                    "method": method,
                }
            ).encode()
            for i in range(0, len(pairs), batch_size)
        ]
        g = service.grid
        print(
            f"run {run}: grid {g.rows}x{g.cols}, method {method} "
            f"({service.routers[service.methods[method].models[0]].name}), "
            f"{len(service.routers)} models loaded; {os.cpu_count()} CPUs"
        )

        # Baseline: the same service in this process, one request at a time, no HTTP.
        base = []
        for b in bodies[: sz.baseline]:
            t = time.perf_counter()
            service.route(RouteRequest.model_validate_json(b))
            base.append(time.perf_counter() - t)
        b50, b99 = stats(base)
        print(
            f"in-process /route ({len(base)}): p50 {b50:.2f} ms, p99 {b99:.2f} ms, "
            f"{len(base) / sum(base):.0f} req/s"
        )
        k = min(5, len(batches))
        t = time.perf_counter()
        for b in batches[:k]:
            service.routes(RoutesRequest.model_validate_json(b))
        base_rps = k * batch_size / (time.perf_counter() - t)
        print(f"in-process /routes ({k} x {batch_size}): {base_rps:.0f} routes/s")

        port = free_port()
        proc = start_server(Path(run), port, Path(tmp) / "server.log")
        try:
            asyncio.run(load(port, b"/route", bodies[: min(200, n)], 4))  # warm up
            p50_at: dict[int, float] = {}
            for c in levels:
                server, client = cpu_s(proc.pid), own_cpu_s()
                lat, errors, wall = asyncio.run(load(port, b"/route", bodies, c))
                server, client = cpu_s(proc.pid) - server, own_cpu_s() - client
                p50, p99 = stats(lat)
                p50_at[c] = p50
                print(
                    f"/route concurrency {c:>2}: {n} requests, p50 {p50:.2f} ms, "
                    f"p99 {p99:.2f} ms, {n / wall:.0f} req/s, errors {errors}; CPU per "
                    f"request: server {server / n * 1000:.2f} ms, client {client / n * 1000:.2f} ms"
                )
            lat, errors, wall = asyncio.run(load(port, b"/routes", batches, 1))
            p50, p99 = stats(lat)
            rps = n_batches * batch_size / wall
            print(
                f"/routes: {n_batches} batches of {batch_size}, p50 {p50:.0f} ms, "
                f"p99 {p99:.0f} ms per batch, {rps:.0f} routes/s, errors {errors}"
            )
            if not args.no_load:
                n_load = args.load_pairs or sz.load_pairs
                if load_test(port, proc.pid, service, method, n_load, args.load_repeats):
                    print("load test: a 5xx other than 503")
        finally:
            stop_server(proc)
    c = 8 if 8 in p50_at else levels[-1]
    print(f"ratio http / in-process p50 at concurrency {c}: {p50_at[c] / b50:.2f}x")
    print(f"ratio http / in-process routes/s in batches: {rps / base_rps:.2f}x")
    if not args.smoke:
        print(
            f"goal (concurrency 8: p50 < {GOAL_P50_MS:g} ms, p99 < {GOAL_P99_MS:g} ms; batches "
            f">= {GOAL_BATCH_RPS:g} routes/s): see the lines above"
        )


if __name__ == "__main__":
    main()
