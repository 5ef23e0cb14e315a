"""Map matching on Apache Spark (``cabbie match --engine spark``): the single-machine run's
artifacts from the same matcher, run in Spark tasks.

1. The driver reads the network and builds the matcher once, so the UBODT (fastmm's table of
   shortest paths, the costly part of a matcher's set-up) is written to RUN/roads/match/ubodt
   before any task starts; tasks load it from there.
2. Spark reads RUN/points.parquet, range-partitions the trip fixes by trip id and sorts each
   partition by (trip, time). One task per partition (``mapInArrow``: Arrow in) loads the
   matcher (once per Python worker, which Spark reuses across tasks) and matches its trips, a
   chunk at a time, with :func:`job.match_chunk`, the single machine's per-trip code; it writes
   each chunk's traversals and statuses to part files named after its attempt (a retried task
   leaves files no one reads) and yields their paths (Arrow out).
3. The driver hands the parts, in trip order (ranges in order, chunks in order), to
   :func:`job.finish_match`, the single machine's last step: traversals.parquet,
   match_rejects.parquet, etm.npz, demos.parquet, accuracy, the manifest.

The fingerprint is the single machine's (the artifacts being the same), so either engine keeps
a match the other made. RUN must be on a filesystem every executor sees.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pyspark
from pyspark import TaskContext
from pyspark.sql import SparkSession
from pyspark.sql import functions as sf
from pyspark.sql.pandas.types import from_arrow_schema

from cabbie.ingest.spark import (
    DEFAULT_MASTER,
    TaskProgress,
    attempt_name,
    spark_session,
    task_errors,
)
from cabbie.progress import Progress
from cabbie.roads.job import (
    CHUNK_TRIPS,
    finish_match,
    match_chunk,
    match_done,
    match_fingerprint,
    trip_arrays,
)
from cabbie.roads.matching import MatchConfig, Matcher
from cabbie.roads.network import read_network
from cabbie.run import Run, write_parquet

#: Trip fixes per partition, at most: about 10 s of matching a task here (~30,000 fixes/s a
#: core), long enough to pay for a task's start, short enough to retry.
PARTITION_FIXES = 200_000
PARTS_ARROW = pa.schema(
    [
        ("part", pa.int32()),
        ("chunk", pa.int32()),
        ("traversals", pa.string()),
        ("status", pa.string()),
        ("trips", pa.int64()),
        ("cpu_s", pa.float64()),  # matching, in this task's process
    ]
)
_MS = pa.timestamp("ms", tz="UTC")


@dataclass(frozen=True)
class MatchJob:
    """What every task needs (sent to the executors with the task)."""

    cfg: MatchConfig
    fp: str  # the match stage's fingerprint: names the matcher a worker keeps
    nodes: str
    edges: str
    ubodt: str
    staging: str
    chunk_trips: int  # trips matched per part file


def run_spark_match(
    run_dir: Path,
    cfg: MatchConfig,
    *,
    master: str = DEFAULT_MASTER,
    progress: Progress | None = None,
    partitions: int | None = None,
    chunk_trips: int = CHUNK_TRIPS,
    spark: SparkSession | None = None,
) -> dict[str, Any]:
    """Match every trip of RUN onto RUN/roads on Spark; write what :func:`job.run_match` writes
    and return its summary (with ``engine``).

    ``partitions``: of the trip fixes (default: twice the cores, or :data:`PARTITION_FIXES`
    fixes each). ``chunk_trips``: trips per part file a task writes. ``spark``: a session to
    use (kept running); by default one on ``master``, stopped after.
    """
    run = Run(run_dir)
    fp = match_fingerprint(run, cfg)  # a missing input fails before Spark starts
    if match_done(run, fp):
        return dict(run.read_manifest().get("roads", {}).get("match", {}))
    own = spark is None and SparkSession.getActiveSession() is None  # else keep it running
    session = spark or spark_session(master, app="cabbie-match")
    try:
        return _match(session, run, cfg, fp, progress, partitions, chunk_trips)
    finally:
        if own:
            session.stop()


def _match(
    spark: SparkSession,
    run: Run,
    cfg: MatchConfig,
    fp: str,
    progress: Progress | None,
    partitions: int | None,
    chunk_trips: int,
) -> dict[str, Any]:
    run.clear_done(run.match_dir)
    t0 = time.perf_counter()
    net = read_network(run.road_nodes, run.road_edges)
    Matcher(net, cfg, run.match_dir / "ubodt")  # writes the UBODT the tasks load
    setup_s = time.perf_counter() - t0
    staging = run.match_dir / ".spark"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    job = MatchJob(cfg, fp, str(run.road_nodes), str(run.road_edges),
                   str(run.match_dir / "ubodt"), str(staging), chunk_trips)  # fmt: skip
    parallelism = max(1, spark.sparkContext.defaultParallelism)
    n = partitions or max(
        2 * parallelism, math.ceil(pq.read_metadata(run.points).num_rows / PARTITION_FIXES)
    )
    fixes = (
        spark.read.parquet(str(run.points))
        .where(sf.col("trip_id").isNotNull())
        .select("trip_id", sf.unix_millis("ts").alias("ts"), "lon", "lat")
    )
    ordered = fixes.repartitionByRange(n, "trip_id").sortWithinPartitions("trip_id", "ts")
    out = ordered.mapInArrow(lambda b: _match_task(b, job), from_arrow_schema(PARTS_ARROW))
    try:
        t1 = time.perf_counter()
        with task_errors(), TaskProgress(spark, progress):
            rows = sorted(out.collect(), key=lambda r: (r["part"], r["chunk"]))
        timings = {
            "setup_s": setup_s,
            "match_s": time.perf_counter() - t1,
            "match_cpu_s": sum(r["cpu_s"] for r in rows),
        }
        engine = {
            "name": "spark",
            "master": spark.sparkContext.master,
            "parallelism": parallelism,
            "partitions": n,
            "pyspark": pyspark.__version__,
        }
        return finish_match(
            run,
            cfg,
            net,
            [Path(r["traversals"]) for r in rows],
            [Path(r["status"]) for r in rows],
            fp,
            timings,
            since=t0,
            engine=engine,
        )
    finally:
        shutil.rmtree(staging, ignore_errors=True)


# --------------------------------------------------------------------------- tasks

#: The matcher a Python worker built, by fingerprint: Spark reuses a worker for many tasks,
#: and building fastmm's network (and loading the UBODT) is paid once per worker, not per task.
_MATCHERS: dict[str, Matcher] = {}


def _matcher(job: MatchJob) -> Matcher:
    if job.fp not in _MATCHERS:
        _MATCHERS.clear()
        net = read_network(Path(job.nodes), Path(job.edges))
        _MATCHERS[job.fp] = Matcher(net, job.cfg, Path(job.ubodt))
    return _MATCHERS[job.fp]


def _match_task(batches: Iterable[pa.RecordBatch], job: MatchJob) -> Iterator[pa.RecordBatch]:
    """A partition's trip fixes (whole trips, by trip and time) -> part files of traversals
    and statuses, a chunk of trips each; yields one row per chunk."""
    held = list(batches)
    if not held or not sum(b.num_rows for b in held):
        return
    table = pa.Table.from_batches(held)
    table = table.set_column(1, "ts", pc.cast(table["ts"], _MS))
    ids, start, lon, lat, t = trip_arrays(table)
    matcher = _matcher(job)
    ctx = TaskContext.get()
    part = ctx.partitionId() if ctx else 0
    for k, a in enumerate(range(0, len(ids), job.chunk_trips)):
        b = min(a + job.chunk_trips, len(ids))
        c0 = time.process_time()
        trav, status = match_chunk(matcher, ids[a:b], start[a : b + 1], lon, lat, t)
        cpu_s = time.process_time() - c0
        paths = [Path(job.staging) / f"{kind}-{k:05d}-{attempt_name()}.parquet"
                 for kind in ("traversals", "status")]  # fmt: skip
        write_parquet(trav, paths[0], fingerprint=job.fp)
        write_parquet(status, paths[1], fingerprint=job.fp)
        yield pa.RecordBatch.from_pydict(
            {
                "part": [part],
                "chunk": [k],
                "traversals": [str(paths[0])],
                "status": [str(paths[1])],
                "trips": [b - a],
                "cpu_s": [cpu_s],
            },
            PARTS_ARROW,
        )
