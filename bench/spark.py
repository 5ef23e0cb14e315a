"""The ingest on Spark: throughput on local[1] and local[2], on a standalone cluster of 1 and 2
workers (one core each), against the DuckDB engine on the same input, in the same run.

Usage: python bench/spark.py [--fixes 1000000] [--files 8] [--dir /tmp/cabbie-bench-spark]
                             [--no-cluster] [--smoke]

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
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.ingest.spark import run_spark_ingest, spark_session
from cabbie.ingest.sparkcluster import LocalCluster
from cabbie.simulate.sample import write_sample

CFG = IngestConfig(tz="Asia/Shanghai")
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
            IngestRequest("parquet", warm, work / "warm", cfg=CFG, glob=True),
            force=True,
            spark=spark,
        )
        out = work / label.replace("[", "-").replace("]", "").replace(" ", "-")
        t = time.perf_counter()
        m = run_spark_ingest(
            IngestRequest("parquet", inp, out, cfg=CFG, glob=True), force=True, spark=spark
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
    args = ap.parse_args()
    if args.smoke:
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
        IngestRequest("parquet", inp, work / "duckdb", cfg=CFG, glob=True), force=True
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


if __name__ == "__main__":
    main()
