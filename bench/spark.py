"""The ingest on Spark: throughput on local[1] and local[2], on a standalone cluster of 1 and 2
workers (one core each), against the DuckDB engine on the same input, in the same run; with
``--match``, map matching on local[1] and local[2] against the single-machine matcher.

Usage: python bench/spark.py [--fixes 1000000] [--files 8] [--dir /tmp/cabbie-bench-spark]
                             [--no-cluster] [--smoke]
       python bench/spark.py --match [--copies 300] [--dir ...] [--smoke]

The input is generated fixes (``cabbie simulate sample``'s generator) in ``--files`` Parquet
files read with ``--glob``. For each Spark master a session is started (its start-up time is
printed apart), one small ingest warms its Python workers up, then the ingest of the input is
timed (``--force``: every stage). Printed: seconds and fixes/s per engine, the clean stage's
steps (read, process, the driver's write), the scaling ratios (2 cores / 1 core, 2 workers /
1 worker) and the overhead ratio (Spark local[2] time / DuckDB engine time). Every Spark run's
artifacts are checked equal to the DuckDB engine's (the manifest's counts and ttm.npz).
``--smoke``: 20,000 fixes, local masters only (seconds to minutes; for the test that keeps
this script working, not a measurement). This machine's cores are shared: read the ratios
next to the load printed with them.

``--match``: a small SUMO city (one morning hour, ~100 taxi trips, its own net as RUN/roads) is
simulated once into --dir; its trip fixes, repeated ``--copies`` times under new trip ids (the
same trips, so the cost per fix is the city's), are the input. ``cabbie match`` runs on it once
per engine, each on a fresh copy of the run (every stage, the UBODT built on the driver
included): the single-machine matcher, then Spark local[1] and local[2] (each session warmed up
by matching the city once). Printed: the stage's seconds, the matching phase's seconds, fixes/s
of each, the scaling ratio (local[2] / local[1]) and the overhead ratios (Spark / single
machine); every Spark run's traversals, rejects, demos and etm.npz are checked equal to the
single machine's. ``--match --smoke``: 3 copies.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.ingest.spark import run_spark_ingest, spark_session
from cabbie.ingest.sparkcluster import LocalCluster
from cabbie.roads.job import run_match
from cabbie.roads.matching import MatchConfig
from cabbie.roads.spark import run_spark_match
from cabbie.simulate.sample import write_sample

CFG = IngestConfig(tz="Asia/Shanghai")
BOX = "beijing-4th-ring"  # the generated fixes' city (parquet implies none)
SMOKE_FIXES = 20_000
WARM_FIXES = 5_000


def _input(work: Path, n: int, files: int) -> Path:
    """Write ``n`` generated fixes as ``files`` Parquet files; return the glob over them."""
    d = work / f"fixes-{n}-{files}"
    if not d.exists():
        d.mkdir(parents=True)
        write_sample(work / "all.parquet", n, seed=1)
        table = pq.read_table(work / "all.parquet")
        step = -(-len(table) // files)
        for i in range(files):
            pq.write_table(table.slice(i * step, step), d / f"part-{i:03d}.parquet")
        (work / "all.parquet").unlink()
    return d / "*.parquet"


def _counts(m: dict[str, Any]) -> dict[str, Any]:
    return {
        s: {k: v for k, v in m["stages"][s].items() if k not in ("seconds", "timings_s")}
        for s in ("clean", "ttm", "demos")
    }


def _same(duck: Path, spark: Path) -> bool:
    with np.load(duck / "ttm.npz") as a, np.load(spark / "ttm.npz") as b:
        return all(a[k].tobytes() == b[k].tobytes() for k in a.files)


def _spark_run(label: str, make: Any, inp: Path, warm: Path, work: Path) -> dict[str, Any]:
    """Start a session with ``make()``, warm it up, time one ingest of ``inp``."""
    t = time.perf_counter()
    spark = make()
    start_s = time.perf_counter() - t
    try:
        run_spark_ingest(
            IngestRequest("parquet", warm, work / "warm", bbox=BOX, cfg=CFG, glob=True),
            force=True,
            spark=spark,
        )
        out = work / label.replace("[", "-").replace("]", "").replace(" ", "-")
        t = time.perf_counter()
        m = run_spark_ingest(
            IngestRequest("parquet", inp, out, bbox=BOX, cfg=CFG, glob=True),
            force=True,
            spark=spark,
        )
        seconds = time.perf_counter() - t
    finally:
        spark.stop()
    return {"label": label, "seconds": seconds, "start_s": start_s, "manifest": m, "out": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixes", type=int, default=1_000_000)
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "cabbie-bench-spark")
    ap.add_argument("--no-cluster", action="store_true", help="local masters only")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: check the script runs")
    ap.add_argument("--match", action="store_true", help="map matching instead of the ingest")
    ap.add_argument("--copies", type=int, default=300, help="--match: times the trips repeat")
    args = ap.parse_args()
    if args.match:
        if args.smoke:
            with tempfile.TemporaryDirectory(prefix="cabbie-bench-spark-") as tmp:
                _bench_match(3, Path(tmp))
        else:
            _bench_match(args.copies, args.dir)
    elif args.smoke:
        with tempfile.TemporaryDirectory(prefix="cabbie-bench-spark-") as tmp:
            _bench(SMOKE_FIXES, 4, Path(tmp), cluster=False)
    else:
        _bench(args.fixes, args.files, args.dir, cluster=not args.no_cluster)


def _bench(n: int, files: int, work: Path, *, cluster: bool) -> None:
    work.mkdir(parents=True, exist_ok=True)
    inp, warm = _input(work, n, files), _input(work, WARM_FIXES, 2)
    print(f"input: {n:,} generated fixes in {files} Parquet files; load {os.getloadavg()[0]:.2f}")
    t = time.perf_counter()
    duck = run_ingest(
        IngestRequest("parquet", inp, work / "duckdb", bbox=BOX, cfg=CFG, glob=True),
        force=True,
    )
    duck_s = time.perf_counter() - t
    rows = duck["stages"]["clean"]["rows_in"]
    runs = [
        _spark_run(m, lambda m=m: spark_session(m), inp, warm, work)
        for m in ("local[1]", "local[2]")
    ]
    if cluster:
        for workers in (1, 2):
            with LocalCluster(work / f"cluster-{workers}", workers=workers) as c:
                runs.append(_spark_run(f"standalone {workers}w", c.session, inp, warm, work))
    print(f"{'engine':<16}{'seconds':>9}{'fixes/s':>12}{'start s':>9}  clean steps (s)")
    print(
        f"{'duckdb':<16}{duck_s:>9.2f}{rows / duck_s:>12,.0f}{'':>9}  "
        f"{duck['stages']['clean']['timings_s']}"
    )
    by = {}
    for r in runs:
        m = r["manifest"]
        assert _counts(m) == _counts(duck) and _same(work / "duckdb", r["out"]), r["label"]
        by[r["label"]] = r["seconds"]
        steps = m["stages"]["clean"]["timings_s"]
        print(
            f"{r['label']:<16}{r['seconds']:>9.2f}{rows / r['seconds']:>12,.0f}"
            f"{r['start_s']:>9.1f}  {steps} ttm {m['stages']['ttm']['seconds']:.1f} "
            f"demos {m['stages']['demos']['seconds']:.1f}"
        )
    print("every Spark run: the DuckDB engine's counts and ttm.npz, byte for byte")
    print(f"scaling local[2] / local[1] throughput: {by['local[1]'] / by['local[2]']:.2f}x")
    if cluster:
        print(
            "scaling standalone 2 / 1 workers throughput: "
            f"{by['standalone 1w'] / by['standalone 2w']:.2f}x"
        )
    print(f"overhead spark local[2] / duckdb: {by['local[2]'] / duck_s:.2f}x")
    print(f"load after: {os.getloadavg()[0]:.2f}")


# --------------------------------------------------------------------------- map matching

MATCH_KEPT = ("roads", "points.parquet", "trips.parquet", "ttm.npz", "manifest.json")
MATCH_TIMES = ("setup_s", "match_s", "fixes_per_s", "match_cpu_s", "fixes_per_cpu_s", "seconds")


def _city(work: Path) -> Path:
    """Simulate the SUMO city once (kept in ``work``); return its run."""
    from cabbie.simulate.sumo.config import tiny_spider
    from cabbie.simulate.sumo.scenario import simulate_sumo

    run = work / "city"
    if not (run / "roads" / "edges.parquet").exists():
        shutil.rmtree(run, ignore_errors=True)
        simulate_sumo(tiny_spider(), run, say=lambda m: None)
    return run


def _fresh(src: Path, to: Path) -> Path:
    """Copy what ``cabbie match`` reads (not its outputs, nor a simulator's truth) to ``to``."""
    shutil.rmtree(to, ignore_errors=True)
    to.mkdir(parents=True)
    for name in MATCH_KEPT:
        if (src / name).is_dir():
            shutil.copytree(src / name, to / name, ignore=shutil.ignore_patterns("match"))
        else:
            shutil.copy2(src / name, to / name)
    for name in ("traversals.parquet", "match_rejects.parquet", "etm.npz", "demos.parquet"):
        (to / "roads" / name).unlink(missing_ok=True)
    return to


def _repeated(city: Path, work: Path, copies: int) -> Path:
    """Return a run whose trip fixes are the city's ``copies`` times over, new trip ids each."""
    run = _fresh(city, work / f"match-input-{copies}")
    pts = pq.read_table(city / "points.parquet")
    pts = pts.filter(pc.is_valid(pts["trip_id"]))
    step = int(pc.max(pts["trip_id"]).as_py()) + 1
    parts = [
        pts.set_column(5, "trip_id", pc.add(pts["trip_id"], pa.scalar(k * step, pa.int64())))
        for k in range(copies)
    ]
    pq.write_table(pa.concat_tables(parts), run / "points.parquet")
    return run


def _same_match(a: Path, b: Path) -> bool:
    for name in ("traversals", "match_rejects", "demos"):
        ta, tb = (pq.read_table(r / "roads" / f"{name}.parquet") for r in (a, b))
        if not ta.equals(tb):
            return False
    with np.load(a / "roads" / "etm.npz") as x, np.load(b / "roads" / "etm.npz") as y:
        return all(x[k].tobytes() == y[k].tobytes() for k in x.files)


def _bench_match(copies: int, work: Path) -> None:
    work.mkdir(parents=True, exist_ok=True)
    city = _city(work)
    inp = _repeated(city, work, copies)
    cfg = MatchConfig()
    print(f"match input: {copies} copies of a SUMO city's trips; load {os.getloadavg()[0]:.2f}")
    t = time.perf_counter()
    single = run_match(_fresh(inp, work / "m-single"), cfg)
    rows = [("single machine", time.perf_counter() - t, 0.0, single)]
    fixes = single["fixes"]
    for master in ("local[1]", "local[2]"):
        t = time.perf_counter()
        spark = spark_session(master, app="cabbie-bench-match")
        start_s = time.perf_counter() - t
        try:
            run_spark_match(_fresh(city, work / "m-warm"), cfg, spark=spark)
            out = _fresh(inp, work / f"m-{master[6]}")
            t = time.perf_counter()
            s = run_spark_match(out, cfg, spark=spark)
            rows.append((f"spark {master}", time.perf_counter() - t, start_s, s))
        finally:
            spark.stop()
        assert _same_match(work / "m-single", out), master
        assert {k: v for k, v in s.items() if k not in (*MATCH_TIMES, "engine")} == {
            k: v for k, v in single.items() if k not in MATCH_TIMES
        }, master
    print(f"{fixes:,} fixes in {single['trips']:,} trips")
    print(f"{'engine':<16}{'stage s':>9}{'fixes/s':>10}{'match s':>9}{'fixes/s':>10}{'start s':>9}")
    for label, secs, start_s, s in rows:
        print(
            f"{label:<16}{secs:>9.2f}{fixes / secs:>10,.0f}{s['match_s']:>9.2f}"
            f"{fixes / s['match_s']:>10,.0f}{start_s:>9.1f}"
        )
    print("every Spark run: the single machine's traversals, rejects, demos and etm.npz")
    by = {label: (secs, s["match_s"]) for label, secs, _, s in rows}
    one, two, base = by["spark local[1]"], by["spark local[2]"], by["single machine"]
    print(f"scaling match local[2] / local[1] throughput: stage {one[0] / two[0]:.2f}x, "
          f"matching {one[1] / two[1]:.2f}x")  # fmt: skip
    print(f"overhead match spark local[1] / single machine: {one[0] / base[0]:.2f}x")
    print(f"overhead match spark local[2] / single machine: {two[0] / base[0]:.2f}x")
    print(f"load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
