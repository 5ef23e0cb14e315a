"""The ingest on Apache Spark (``cabbie ingest --engine spark``): the DuckDB engine's artifacts
from the same functions, run in Spark tasks.

Nothing here restates a rule of the ingest; the tasks call the single-machine engine's code:

1. ``read``: the input files are cut into shards (whole files, in the order the reader lists
   them, so a file's ``fid`` is its shard's first fid plus its place in the shard). One task per
   shard registers the reader's view ``src`` over its files in DuckDB (:mod:`readers`), writes
   the rows the SQL checks reject (:func:`sql.copy_sql_rejects`) to a part file and hands the
   rest (:func:`sql.candidates`) to Spark as Arrow. Spark keeps them (memory, then disk).
2. ``process``: Spark range-partitions the rows by vehicle and sorts each partition by
   (vehicle, t, fid, line), DuckDB's ``ORDER BY``; one task per partition re-cuts its Arrow
   batches into batches of whole vehicles and runs the DuckDB engine's clean loop on them
   (:meth:`job.CleanStage.write_batches`: cleaning, trips, grid matching, the four tables) into
   part files, numbering the trips from 0. Partitions hold ranges of vehicles in order, so the
   trip ids of the single-machine run are the part's ids plus the trips of the parts before.
3. The driver writes each table as the one Parquet file of a run (:mod:`sink`), parts in
   partition order with their trip ids shifted: the rows in the DuckDB engine's order (the
   rejects, which that engine writes as it goes, compare equal once sorted).
4. ``ttm``: Spark hashes the moves by (day, slot, direction, row, col) and each task runs the
   maps' SQL aggregation (:func:`ttm.aggregate_sql`) on its keys; the driver only places the
   aggregated rows in the tensor (:func:`ttm.maps_from_rows`).
5. ``demos``: one task per range of trip ids runs :func:`demos.write_demos` on that range.

Stages resume as the DuckDB engine's do (:func:`job.run_stages`; the fingerprint is the same,
the artifacts being the same). Input, output and the staging parts under ``RUN/.spark`` must
be on a filesystem every executor sees (one machine, or a shared one). A task writes only files
named after its own attempt, renamed into place atomically, so a retried task (a worker lost,
Spark's fault tolerance) leaves the same files.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pyspark
from pyspark import StorageLevel, TaskContext
from pyspark.sql import DataFrame, SparkSession
from pyspark.sql.pandas.types import from_arrow_schema

import cabbie
from cabbie.db import connect, literal
from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.ingest import schema
from cabbie.ingest.archives import stored
from cabbie.ingest.batch import shift_trips, whole_vehicles
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.demos import write_demos
from cabbie.ingest.job import (
    BY_VEHICLE_BATCH_ROWS,
    REJECTS_CODED,
    CleanStage,
    IngestRequest,
    manifest_head,
    prepare_out,
    reason_counts,
    run_stages,
    ttm_entry,
)
from cabbie.ingest.readers import Source, VehicleReader, input_paths, reader_taking
from cabbie.ingest.sink import ParquetSink
from cabbie.ingest.sql import candidates, copy_sql_rejects, count_rows, merge_rejects
from cabbie.ingest.ttm import aggregate_sql, maps_from_rows
from cabbie.progress import Progress
from cabbie.run import Run

#: A shard holds whole files up to about this many stored bytes (fewer when that would leave
#: fewer than four shards per core).
SHARD_BYTES = 64 * 1024**2
#: Rows per partition of the process stage (and moves per task of ttm and demos), at least.
PARTITION_ROWS = 1_000_000
DEFAULT_MASTER = "local[*]"

CANDIDATES_ARROW = pa.schema(
    [
        ("fid", pa.int32()),
        ("line", pa.int64()),
        ("vehicle", pa.string()),
        ("vnum", pa.float64()),  # the vehicle as a number where its type is one (sort order)
        ("t", pa.float64()),
        ("lon", pa.float64()),
        ("lat", pa.float64()),
        ("occupied", pa.bool_()),
        ("trip_key", pa.string()),
    ]
)
TTM_ARROW = pa.schema(
    [
        ("day_no", pa.int64()),
        ("slot", pa.int16()),
        ("direction", pa.int8()),
        ("row", pa.int16()),
        ("col", pa.int16()),
        ("stat", pa.float64()),
        ("n", pa.int64()),
    ]
)
PART_ARROW = pa.schema([("part", pa.int32()), ("dir", pa.string()), ("counts", pa.string())])
DEMOS_ARROW = pa.schema([("part", pa.int32()), ("path", pa.string()), ("rows", pa.int64())])
_INTEGERS = ("TINYINT", "SMALLINT", "INTEGER", "BIGINT", "HUGEINT")
#: DuckDB's number types: a vehicle column of these sorts as a number (DuckDB's ORDER BY).
_NUMERIC_TYPES = (*_INTEGERS, *("U" + t for t in _INTEGERS), "FLOAT", "DOUBLE")


class SparkError(CabbieError):
    """Spark could not run the ingest (no Java, a bad --master); the message says what to do."""


@dataclass(frozen=True)
class Shard:
    """Whole input files read by one task: ``paths`` given to the reader, which lists ``names``
    (the files' names in the run, with fids ``first_fid``, ``first_fid + 1``, ...)."""

    index: int
    paths: tuple[str, ...]
    names: tuple[str, ...]
    first_fid: int


@dataclass(frozen=True)
class Job:
    """What every task needs (sent to the executors with the task)."""

    fmt: str
    columns: dict[str, str]
    grid: Grid
    cfg: IngestConfig
    staging: str
    batch_rows: int


def plan_shards(req: IngestRequest, parallelism: int) -> list[Shard]:
    """Cut the input into shards of whole files, in the order the reader reads the files.

    A directory is read file by file (its files, in the reader's order, are the units); a
    file, a zip or a tar is one unit (an archive's members are listed here, as the reader
    would).
    """
    reader = reader_taking(req.fmt, req.columns)
    units: list[tuple[str, list[str], int]] = []  # (path, names, stored bytes)
    for path in input_paths(req.input, glob=req.glob):
        if not reader.suffixes:
            units.append((str(path), [str(path)], _size(path)))
        elif path.is_dir():
            units += [(s.name, [s.name], s.size) for s in stored([path], reader.suffixes)]
        else:
            items = list(stored([path], reader.suffixes))
            units.append((str(path), [s.name for s in items], sum(s.size for s in items)))
    total = sum(size for _, _, size in units)
    target = max(1, min(SHARD_BYTES, total // max(4 * parallelism, 1)))
    shards: list[Shard] = []
    paths: list[str] = []
    names: list[str] = []
    size, fid = 0, 0
    for unit, unit_names, unit_size in units:
        paths.append(unit)
        names += unit_names
        size += unit_size
        if size >= target:
            shards.append(Shard(len(shards), tuple(paths), tuple(names), fid))
            fid += len(names)
            paths, names, size = [], [], 0
    if paths:
        shards.append(Shard(len(shards), tuple(paths), tuple(names), fid))
    return shards


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


# --------------------------------------------------------------------------- the session


def spark_session(
    master: str = DEFAULT_MASTER,
    *,
    app: str = "cabbie-ingest",
    conf: dict[str, str] | None = None,
) -> SparkSession:
    """Return a Spark session on ``master`` whose Python workers run this interpreter and this
    cabbie (executors started from elsewhere need both at the same paths), or SparkError.

    ``conf``: more Spark settings (``spark.executor.memory``, ...)."""
    here = str(Path(cabbie.__file__).resolve().parents[1])
    os.environ.setdefault("PYSPARK_PYTHON", sys.executable)
    path = os.environ.get("PYTHONPATH", "")
    if here not in path.split(os.pathsep):  # local mode's workers inherit the environment
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (here, path) if p)
    builder = (
        SparkSession.builder.master(master)
        .appName(app)
        .config("spark.pyspark.python", os.environ["PYSPARK_PYTHON"])
        .config("spark.executorEnv.PYTHONPATH", os.environ["PYTHONPATH"])
        .config("spark.sql.session.timeZone", "UTC")
        .config("spark.ui.showConsoleProgress", "false")
    )
    for key, value in (conf or {}).items():
        builder = builder.config(key, value)
    try:
        spark = builder.getOrCreate()
    except Exception as exc:  # no Java, a master that does not answer, a bad URL
        raise SparkError(
            f"--master {master}: Spark did not start ({_first_line(exc)}); it needs Java 17+ "
            "(`java -version`) and a master such as local[2] or spark://HOST:7077"
        ) from None
    spark.sparkContext.setLogLevel("ERROR")
    return spark


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else type(exc).__name__


#: A CabbieError raised in a task reaches the driver as text inside Spark's error.
_TASK_ERROR = re.compile(r"cabbie\.[\w.]*?(\w+Error): (.+)")


@contextmanager
def task_errors() -> Iterator[None]:
    """Turn a CabbieError raised in a Spark task back into one (its one-line message)."""
    try:
        yield
    except CabbieError:
        raise
    except Exception as exc:
        found = _TASK_ERROR.findall(str(exc))
        if found:
            raise CabbieError(found[-1][1].strip()) from None
        raise


class TaskProgress:
    """Report ("tasks", done, total) of the running Spark stages every half second."""

    def __init__(self, spark: SparkSession, progress: Progress | None) -> None:
        self._tracker = spark.sparkContext.statusTracker()
        self._progress = progress
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def __enter__(self) -> TaskProgress:
        if self._progress is not None:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _poll(self) -> None:
        assert self._progress is not None
        while not self._stop.wait(0.5):
            found = [self._tracker.getStageInfo(s) for s in self._tracker.getActiveStageIds()]
            infos = [i for i in found if i is not None]
            if infos:
                done = sum(i.numCompletedTasks for i in infos)
                self._progress("tasks", done, sum(i.numTasks for i in infos))


# --------------------------------------------------------------------------- the ingest


def run_spark_ingest(
    req: IngestRequest,
    *,
    master: str = DEFAULT_MASTER,
    force: bool = False,
    progress: Progress | None = None,
    partitions: int | None = None,
    batch_rows: int = BY_VEHICLE_BATCH_ROWS,
    spark: SparkSession | None = None,
) -> dict[str, Any]:
    """Run (or resume) the ingest of ``req`` on Spark and return the manifest it wrote: the
    DuckDB engine's artifacts (:func:`cabbie.ingest.job.run_ingest`).

    ``partitions``: of the process stage (default: a core's share or a million rows each).
    ``spark``: a session to use (kept running); by default one on ``master``, stopped after.
    """
    if req.bbox == "data":
        raise SparkError(
            "--bbox data: the Spark engine needs the grid's extent given (a preset or "
            "minlon,minlat,maxlon,maxlat); `cabbie ingest --bbox data` on the DuckDB engine "
            "writes the one it finds to the run's manifest (grid)"
        )
    grid = Grid.from_spec(req.bbox, req.size)
    reader_taking(req.fmt, req.columns)  # a bad format or input fails before Spark starts
    input_paths(req.input, glob=req.glob)
    run = Run(req.out)
    prepare_out(run.root)
    own = spark is None and SparkSession.getActiveSession() is None  # else keep it running
    session = spark or spark_session(master)
    try:
        engine = SparkIngest(session, req, grid, run, progress, partitions, batch_rows)
        return engine.ingest(force=force)
    finally:
        if own:
            session.stop()


class SparkIngest:
    """One ingest on a Spark session: the stages of :func:`run_spark_ingest`."""

    def __init__(
        self,
        spark: SparkSession,
        req: IngestRequest,
        grid: Grid,
        run: Run,
        progress: Progress | None,
        partitions: int | None,
        batch_rows: int,
    ) -> None:
        self.spark, self.req, self.grid, self.run = spark, req, grid, run
        self.progress = progress
        self.parallelism = max(1, spark.sparkContext.defaultParallelism)
        self.partitions = partitions
        self.staging = run.root / ".spark"
        self.job = Job(req.fmt, req.columns, grid, req.cfg, str(self.staging), batch_rows)
        self.shards = plan_shards(req, self.parallelism)
        self.files = [name for s in self.shards for name in s.names]

    def ingest(self, *, force: bool) -> dict[str, Any]:
        """Run the stages (resuming as the DuckDB engine does) and return the manifest."""
        manifest = manifest_head(self.req, self.files, self.grid)
        manifest["engine"] = {
            "name": "spark",
            "master": self.spark.sparkContext.master,
            "parallelism": self.parallelism,
            "pyspark": pyspark.__version__,
        }
        fp = manifest["fingerprint"]
        runners: dict[str, Callable[[], dict[str, Any]]] = {
            "clean": lambda: self.clean(fp),
            "ttm": lambda: self.ttm(fp),
            "demos": lambda: self.demos(fp),
        }
        try:
            with task_errors(), TaskProgress(self.spark, self.progress):
                run_stages(self.run, manifest, runners, force=force)
        finally:
            shutil.rmtree(self.staging, ignore_errors=True)
        return manifest

    # ----------------------------------------------------------------------- clean

    def clean(self, fp: str) -> dict[str, Any]:
        """The clean stage: read, process, then write the four tables; its manifest entry."""
        t0 = time.perf_counter()
        shutil.rmtree(self.staging, ignore_errors=True)
        self.staging.mkdir(parents=True)
        job, shards = self.job, self.shards
        read = self.spark.range(len(shards), numPartitions=max(len(shards), 1)).mapInArrow(
            lambda batches: _read_task(batches, job, shards), from_arrow_schema(CANDIDATES_ARROW)
        )
        cands = read.persist(StorageLevel.MEMORY_AND_DISK)
        try:
            n_cands = cands.count()
            read_s = time.perf_counter() - t0
            shard_stats = [_read_json(self.staging / f"shard-{s.index:05d}.json") for s in shards]
            parts = self._process(cands, n_cands, shard_stats)
        finally:
            cands.unpersist()
        process_s = time.perf_counter() - t0 - read_s
        entry = self._write_clean(shard_stats, parts, fp)
        entry["seconds"] = time.perf_counter() - t0
        entry["timings_s"] = {
            "read": round(read_s, 3),
            "process": round(process_s, 3),
            "write": round(time.perf_counter() - t0 - read_s - process_s, 3),
        }
        return entry

    def _process(
        self, cands: DataFrame, n_cands: int, shard_stats: list[dict[str, Any]]
    ) -> list[dict[str, Any]]:
        """Run the process stage over ``cands``; return the summary of each partition that
        has rows, in partition order."""
        local = {s["time_is_local"] for s in shard_stats}
        if len(local) > 1:
            raise schema.InputError(
                f"{self.req.input}: the files disagree on whether times are local wall-clock "
                "time or UTC (their time columns have different types); ingest them apart"
            )
        numeric = bool(shard_stats) and all(s["vehicle_numeric"] for s in shard_stats)
        keys = ["vnum", "vehicle"] if numeric else ["vehicle"]  # DuckDB's ORDER BY vehicle
        n = self.partitions or max(self.parallelism, math.ceil(n_cands / PARTITION_ROWS))
        job = self.job
        files = pa.array(self.files, pa.string())
        time_is_local = bool(local.pop()) if local else False
        self.spark.conf.set("spark.sql.execution.arrow.maxRecordsPerBatch", str(job.batch_rows))
        ordered = cands.repartitionByRange(n, *keys).sortWithinPartitions(*keys, "t", "fid", "line")
        out = ordered.mapInArrow(
            lambda batches: _process_task(batches, job, files, time_is_local),
            from_arrow_schema(PART_ARROW),
        )
        # Spark runs no Python for an empty partition: it has no summary and no parts.
        rows = sorted(out.collect(), key=lambda r: r["part"])
        return [{"dir": r["dir"], **json.loads(r["counts"])} for r in rows]

    def _write_clean(
        self, shard_stats: list[dict[str, Any]], parts: list[dict[str, Any]], fp: str
    ) -> dict[str, Any]:
        """Write points, trips, moves and rejects from the parts; return the stage's counts."""
        run = self.run
        rows_in = sum(s["rows"] for s in shard_stats)
        counts: Counter[str] = Counter()
        for p in parts:
            counts.update({k: v for k, v in p.items() if isinstance(v, int)})
        done = 0
        with ThreadPoolExecutor(max_workers=1) as pool:
            for name, sch in (
                ("points", schema.POINTS_SCHEMA),
                ("trips", schema.TRIPS_SCHEMA),
                ("moves", schema.MOVES_SCHEMA),
            ):
                with ParquetSink(getattr(run, name), sch, pool, fingerprint=fp) as sink:
                    first_trip = 0
                    for p in parts:
                        for table in _part_tables(Path(p["dir"]) / f"{name}.parquet"):
                            sink.write(shift_trips(table, first_trip))
                        first_trip += p["trips"]
                        if name == "points" and self.progress:
                            done += p["rows_in"]
                            self.progress("rows", done, rows_in)
        sql_parts = [Path(s["rejects"]) for s in shard_stats]
        clean_parts = [Path(p["dir"]) / "rejects.parquet" for p in parts]
        rejected = self._write_rejects(sql_parts + clean_parts, fp)
        kept = counts["rows_kept"]
        if kept + sum(rejected.values()) != rows_in:
            raise RuntimeError(
                f"internal accounting error: {kept} kept + {sum(rejected.values())} rejected "
                f"of {rows_in} rows"
            )
        own = ("rows_in", "rows_kept", "trips", "moves", "clean_rejected")
        stats = {k: v for k, v in counts.items() if k not in own}
        return {
            "done": True,
            "lines_skipped": sum(s["lines_skipped"] for s in shard_stats),
            "rows_in": rows_in,
            "rows_kept": kept,
            "rows_rejected": sum(rejected.values()),
            "rejected": {r: rejected[r] for r in schema.REASONS if rejected.get(r)},
            "trips": counts["trips"],
            "moves": counts["moves"],
            **stats,
        }

    def _write_rejects(self, parts: list[Path], fp: str) -> dict[str, int]:
        """Write rejects.parquet from the parts as the DuckDB engine writes it for this input
        (its by-vehicle path writes as it goes, the other merges in DuckDB); counts by reason."""
        if not isinstance(reader_taking(self.req.fmt, self.req.columns), VehicleReader):
            return merge_rejects(
                connect(self.run.root / ".duckdb_tmp"), parts, self.run.rejects, fingerprint=fp
            )
        rejected: Counter[str] = Counter()
        with (
            ThreadPoolExecutor(max_workers=1) as pool,
            ParquetSink(
                self.run.rejects,
                schema.REJECTS_SCHEMA,
                pool,
                fingerprint=fp,
                dictionary=REJECTS_CODED,
            ) as sink,
        ):
            for part in parts:
                for table in _part_tables(part):
                    table = table.select(schema.REJECTS_SCHEMA.names)
                    ts = table.column("ts").cast(pa.timestamp("ms", tz="UTC"), safe=False)
                    sink.write(table.set_column(3, "ts", ts))
                    rejected.update(reason_counts(table))
        return dict(rejected)

    # ----------------------------------------------------------------------- ttm, demos

    def ttm(self, fp: str) -> dict[str, Any]:
        """The ttm stage: moves aggregated in Spark, the maps assembled here."""
        t0 = time.perf_counter()
        keys = ("day", "slot", "direction", "row", "col")
        moves = self.spark.read.parquet(str(self.run.moves)).select(*keys, "traverse_s")
        n = max(
            self.parallelism, math.ceil(pq.read_metadata(self.run.moves).num_rows / PARTITION_ROWS)
        )
        cfg = self.req.cfg
        agg = moves.repartition(n, *keys).mapInArrow(
            lambda b: _ttm_task(b, cfg), from_arrow_schema(TTM_ARROW)
        )
        rows = agg.toArrow()
        arrays = {name: rows.column(name).to_numpy() for name in TTM_ARROW.names}
        return ttm_entry(maps_from_rows(arrays, self.grid, cfg), self.run, fp, since=t0)

    def demos(self, fp: str) -> dict[str, Any]:
        """The demos stage: a task per range of trip ids, the parts concatenated here."""
        t0 = time.perf_counter()
        self.staging.mkdir(parents=True, exist_ok=True)
        n_trips = pq.read_metadata(self.run.trips).num_rows
        n_moves = pq.read_metadata(self.run.moves).num_rows
        n = max(1, min(max(n_trips, 1), max(self.parallelism, math.ceil(n_moves / PARTITION_ROWS))))
        bounds = np.linspace(0, n_trips, n + 1).round().astype(np.int64).tolist()
        run, staging = self.run, str(self.staging)
        out = self.spark.range(n, numPartitions=n).mapInArrow(
            lambda b: _demos_task(b, run, staging, bounds), from_arrow_schema(DEMOS_ARROW)
        )
        parts = sorted(out.collect(), key=lambda r: r["part"])
        rows = 0
        with ThreadPoolExecutor(max_workers=1) as pool:
            sch = pq.read_schema(parts[0]["path"])
            with ParquetSink(run.demos, sch.remove_metadata(), pool, fingerprint=fp) as sink:
                for p in parts:
                    for table in _part_tables(Path(p["path"])):
                        sink.write(table)
                        rows += len(table)
        return {"done": True, "seconds": time.perf_counter() - t0, "rows": rows}


def _part_tables(path: Path) -> Iterator[pa.Table]:
    """Yield a part file's row groups as tables (memory holds one)."""
    f = pq.ParquetFile(path)
    for i in range(f.num_row_groups):
        yield f.read_row_group(i)


def _read_json(path: Path) -> dict[str, Any]:
    result: dict[str, Any] = json.loads(path.read_text())
    return result


# --------------------------------------------------------------------------- tasks


def attempt_name() -> str:
    """Return a name unique to this task attempt (for the files it writes)."""
    ctx = TaskContext.get()
    return f"{ctx.partitionId()}-{ctx.taskAttemptId()}" if ctx else f"{os.getpid()}"


def _read_task(
    batches: Iterable[pa.RecordBatch], job: Job, shards: list[Shard]
) -> Iterator[pa.RecordBatch]:
    """The read stage's task: each shard id in ``batches`` -> its candidate rows."""
    for batch in batches:
        for index in batch.column(0).to_pylist():
            yield from _read_shard(shards[index], job)


def _read_shard(shard: Shard, job: Job) -> Iterator[pa.RecordBatch]:
    """Register the shard's ``src``, write its SQL rejects and its summary, yield the rest."""
    staging = Path(job.staging)
    con = connect(staging / f".duckdb-{attempt_name()}")
    con.sql("SET threads = 1")  # a task is one core's work
    reader = reader_taking(job.fmt, job.columns)
    src: Source = reader.register(con, [Path(p) for p in shard.paths], job.columns)
    if tuple(src.files) != shard.names:
        raise RuntimeError(f"internal error: shard {shard.index} lists other files than planned")
    rows = count_rows(con, "src")
    rejects = staging / f"sql-rejects-{shard.index:05d}.parquet"
    tmp = staging / f".sql-rejects-{shard.index:05d}-{attempt_name()}.parquet"
    n_rejects = copy_sql_rejects(con, job.grid, list(src.files), tmp)
    by_reason = con.sql(
        f"SELECT reason, count(*) FROM read_parquet({literal(tmp)}) GROUP BY 1"
    ).fetchall()
    os.replace(tmp, rejects)
    vtype = str(con.sql("SELECT vehicle FROM src").types[0]).upper()
    numeric = vtype in _NUMERIC_TYPES or vtype.startswith("DECIMAL")
    summary = {
        "rows": rows,
        "sql_rejects": n_rejects,
        "rejected": {str(r): int(k) for r, k in by_reason},
        "lines_skipped": src.lines_skipped,
        "time_is_local": src.time_is_local,
        "vehicle_numeric": numeric,
        "rejects": str(rejects),
    }
    tmp_json = staging / f".shard-{shard.index:05d}-{attempt_name()}.json"
    tmp_json.write_text(json.dumps(summary))
    os.replace(tmp_json, staging / f"shard-{shard.index:05d}.json")
    vnum = "CAST(vehicle AS DOUBLE)" if numeric else "NULL::DOUBLE"
    cand = con.sql(f"""
        SELECT fid + {shard.first_fid} AS fid, line, CAST(vehicle AS VARCHAR) AS vehicle,
               {vnum} AS vnum, t, lon, lat, occupied, trip_key
        FROM ({candidates(job.grid)})
    """)
    for rb in cand.to_arrow_reader(job.batch_rows):
        yield pa.Table.from_batches([rb]).cast(CANDIDATES_ARROW).combine_chunks().to_batches()[0]
    con.close()


def _coalesced(batches: Iterable[pa.RecordBatch], rows: int) -> Iterator[pa.RecordBatch]:
    """Join consecutive batches into batches of ``rows`` rows or more (the last: the rest)."""
    held: list[pa.RecordBatch] = []
    size = 0
    for b in batches:
        held.append(b)
        size += b.num_rows
        if size >= rows:
            yield pa.Table.from_batches(held).combine_chunks().to_batches()[0]
            held, size = [], 0
    if size:
        yield pa.Table.from_batches(held).combine_chunks().to_batches()[0]


def _process_task(
    batches: Iterable[pa.RecordBatch], job: Job, files: pa.Array, time_is_local: bool
) -> Iterator[pa.RecordBatch]:
    """The process stage's task: a partition's sorted rows -> part files of the four tables
    (trip ids from 0) by the DuckDB engine's clean loop; yields the partition's summary."""
    ctx = TaskContext.get()
    part = ctx.partitionId() if ctx else 0
    root = Path(job.staging) / f"part-{attempt_name()}"
    src = Source(job.fmt, files.to_pylist(), time_is_local=time_is_local)
    stage = CleanStage(
        duckdb.connect(), src, job.grid, job.cfg, Run(root), "", None, job.batch_rows
    )
    root.mkdir(parents=True, exist_ok=True)
    rows = (b.drop_columns(["vnum"]) for b in _coalesced(batches, job.batch_rows))
    tables = whole_vehicles(rows)  # any iterable of batches
    stage.write_batches(((None, t) for t in tables), stage.run.rejects, lambda: 0)
    counts = stage.counts.as_dict()
    counts.pop("rows_rejected")
    counts.pop("rejected")
    counts["clean_rejected"] = sum(stage.counts.rejected.values())
    yield pa.RecordBatch.from_pydict(
        {"part": [part], "dir": [str(root)], "counts": [json.dumps(counts)]}, PART_ARROW
    )


def _ttm_task(batches: Iterable[pa.RecordBatch], cfg: IngestConfig) -> Iterator[pa.RecordBatch]:
    """The ttm stage's task: every move of some (day, slot, direction, row, col) -> their
    aggregated rows, by the maps' SQL."""
    held = list(batches)
    if not held:
        return
    con = duckdb.connect()
    con.sql("SET threads = 1")
    con.register("moves_part", pa.Table.from_batches(held))
    table = con.sql(aggregate_sql("moves_part", cfg)).fetch_arrow_table()
    table = table.rename_columns(TTM_ARROW.names).cast(TTM_ARROW)
    yield from table.combine_chunks().to_batches()
    con.close()


def _demos_task(
    batches: Iterable[pa.RecordBatch], run: Run, staging: str, bounds: list[int]
) -> Iterator[pa.RecordBatch]:
    """The demos stage's task: each range number -> a part file of its trips' demos."""
    for batch in batches:
        for i in batch.column(0).to_pylist():
            con = connect()
            con.sql("SET threads = 1")
            path = Path(staging) / f"demos-{i:05d}-{attempt_name()}.parquet"
            rows = write_demos(
                con, run.moves, run.trips, path, trip_range=(bounds[i], bounds[i + 1])
            )
            con.close()
            yield pa.RecordBatch.from_pydict(
                {"part": [i], "path": [str(path)], "rows": [rows]}, DEMOS_ARROW
            )
