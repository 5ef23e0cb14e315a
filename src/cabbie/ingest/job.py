"""The ingest job: raw input -> RUN/ points, rejects, trips, moves, ttm.npz, demos, manifest.

Stages (each skipped on a re-run when its inputs and settings are unchanged, so an interrupted
ingest resumes at the first unfinished stage). Every artifact records the fingerprint it was made
with (:func:`cabbie.run.made_with`) and the manifest is rewritten after each stage; a stage is
kept only when the manifest's entry and each of its own artifacts carry this ingest's
fingerprint, so a re-ingest with other settings, killed at any point, never leaves a mix that a
later command trusts:

1. ``clean``: DuckDB parses the input (:mod:`readers`), rejects what needs no ordering and sorts
   the rest by (vehicle, time) (:mod:`sql`); the sorted stream is read in batches of whole
   vehicles, and each batch is cleaned, split into trips and matched to the grid with vectorised
   numpy (:mod:`batch`), then written by background Parquet writers (:mod:`sink`). Writes
   points, rejects, trips and moves.
2. ``ttm``: moves -> ttm.npz (:mod:`ttm`).
3. ``demos``: moves + trips -> demos.parquet (:mod:`demos`).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cabbie import __version__
from cabbie.db import connect
from cabbie.grid import Grid, parse_size
from cabbie.ingest import schema
from cabbie.ingest.batch import (
    BatchResult,
    Counts,
    add_window_codes,
    process_vehicles,
    whole_vehicles,
)
from cabbie.ingest.byvehicle import (
    VehicleStream,
    row_rejects_table,
    sorted_candidates,
    sql_reasons,
)
from cabbie.ingest.clock import Clock
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.demos import write_demos
from cabbie.ingest.readers import Source, bbox_for, input_paths, open_source
from cabbie.ingest.sink import ParquetSink
from cabbie.ingest.sql import RejectTail, count_rows, data_bbox, merge_rejects, sorted_rows
from cabbie.ingest.ttm import build_ttm
from cabbie.maps import TrafficMaps
from cabbie.progress import Progress
from cabbie.run import Run, made_with, write_json


@dataclass
class IngestRequest:
    """Everything that determines an ingest's output (and so its resume fingerprint)."""

    fmt: str
    input: Path
    out: Path
    #: A preset, 'minlon,minlat,maxlon,maxlat' or 'data'; '' (the default): the format's city
    #: (``Reader.default_bbox``), else the data's own extent.
    bbox: str = ""
    size: str = "20x20"
    columns: dict[str, str] = field(default_factory=dict)
    cfg: IngestConfig = field(default_factory=IngestConfig)
    glob: bool = False  # ``input`` is a pattern (--glob); otherwise it is read literally

    def __post_init__(self) -> None:
        self.bbox = bbox_for(self.fmt, self.bbox)

    def input_fingerprint(self) -> list[Any]:
        """Return (path, size, mtime) of the input files, to notice a changed input.

        Files under ``out`` are not input (``--out`` may be inside the input directory).
        """
        out = Path(self.out).resolve()
        files: list[Path] = []
        for p in input_paths(self.input, glob=self.glob):
            files += sorted(p.rglob("*")) if p.is_dir() else [p]
        return [
            (str(f), f.stat().st_size, int(f.stat().st_mtime))
            for f in files
            if f.is_file() and not f.resolve().is_relative_to(out)
        ]


def run_ingest(
    req: IngestRequest,
    *,
    force: bool = False,
    progress: Progress | None = None,
    batch_rows: int = 1_000_000,
) -> dict[str, Any]:
    """Run (or resume) the ingest and return the manifest it wrote.

    ``progress`` is told ``("rows", done, total)`` after each batch of the clean stage.
    """
    run = Run(req.out)
    existed = run.root.exists()
    prepare_out(run.root)
    scratch = run.root / ".duckdb_tmp"
    con = connect(scratch)
    try:
        return _run_stages(con, req, run, force, progress, batch_rows)
    finally:
        con.close()  # DuckDB removes its spill files; the empty folders go too
        with contextlib.suppress(OSError):
            scratch.rmdir()
            if not existed:  # a refused ingest into a new directory leaves none behind
                run.root.rmdir()


def _run_stages(
    con: duckdb.DuckDBPyConnection,
    req: IngestRequest,
    run: Run,
    force: bool,
    progress: Progress | None,
    batch_rows: int,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    grid = Grid.from_spec(req.bbox, req.size) if req.bbox != "data" else None  # fail fast
    # A reader that streams by vehicle needs no view ``src``; only --bbox data queries it.
    view = req.bbox == "data"
    src = open_source(con, req.fmt, req.input, columns=req.columns, glob=req.glob, view=view)
    read_s = time.perf_counter() - t0  # reading the input into ``src`` (unless it streams)
    grid = grid or _data_grid(con, req)
    manifest = manifest_head(req, src.files, grid)
    fp = manifest["fingerprint"]
    open_s = time.perf_counter() - t0
    clean = CleanStage(
        con, src, grid, req.cfg, run, fp, progress, batch_rows, open_s=open_s, read_s=read_s
    )
    runners: dict[str, Callable[[], dict[str, Any]]] = {
        "clean": clean.run_stage,
        "ttm": lambda: _ttm_stage(con, run, grid, req.cfg, fp),
        "demos": lambda: _demos_stage(con, run, fp),
    }
    run_stages(run, manifest, runners, force=force)
    return manifest


def run_stages(
    run: Run,
    manifest: dict[str, Any],
    runners: dict[str, Callable[[], dict[str, Any]]],
    *,
    force: bool,
) -> None:
    """Run each stage of :func:`stage_artifacts` by ``runners`` (name -> manifest entry), or
    keep its previous entry when it is done with this fingerprint; the manifest is rewritten
    after each stage. Every engine's ingest goes through here (one resume rule)."""
    fp = manifest["fingerprint"]
    old = {} if force else _recorded_stages(run)
    stages: dict[str, Any] = {}
    manifest["stages"] = stages
    redo = False  # once a stage is redone, every later one is too (it reads what changed)
    for name, files in stage_artifacts(run).items():
        redo = redo or not _kept(old.get(name), fp, files)
        stages[name] = {**runners[name](), "fingerprint": fp} if redo else old[name]
        write_json(run.manifest, manifest)  # after each stage: it never claims more than is done


def stage_artifacts(run: Run) -> dict[str, tuple[Path, ...]]:
    """Return each ingest stage's artifacts, in the order the stages run."""
    return {
        "clean": (run.points, run.rejects, run.trips, run.moves),
        "ttm": (run.ttm,),
        "demos": (run.demos,),
    }


#: Batches of the by-vehicle path: smaller than DuckDB's, since fresh memory is what costs on
#: this machine (a quarter of the rows per batch: 15% faster, 150 MB less peak memory).
BY_VEHICLE_BATCH_ROWS = 250_000
#: Batches processed side by side (numpy and Arrow release the GIL in their array work), in
#: threads beside DuckDB's fetches and the sinks' writes; written in stream order.
PROCESS_THREADS = 2

#: The rejects' text columns, built as dictionary arrays (:func:`tables.coded`).
REJECTS_CODED = ("source", "vehicle_id", "reason")


def reason_counts(rejects: pa.Table) -> dict[str, int]:
    """Return the number of rejected rows by reason."""
    counts = pc.value_counts(rejects.column("reason"))
    return {
        str(r): int(n)
        for r, n in zip(
            counts.field("values").to_pylist(), counts.field("counts").to_pylist(), strict=True
        )
    }


def prepare_out(root: Path) -> None:
    """Create the run directory and check it is writable, or raise InputError naming it."""
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
        (root / ".duckdb_tmp").mkdir(exist_ok=True)
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise schema.InputError(
            f"--out {root}: cannot write a run directory there ({why})"
        ) from None


def manifest_head(req: IngestRequest, files: list[str], grid: Grid) -> dict[str, Any]:
    """Return the manifest's head: what was read (``files``: the input files' names), with which
    settings, and its fingerprint."""
    extra = [req.fmt, req.columns, grid.to_dict(), req.input_fingerprint()]
    fp = req.cfg.fingerprint(*extra, *(["glob"] if req.glob else []))
    return {
        "cabbie_version": __version__,
        "fingerprint": fp,
        "format": req.fmt,
        "input": str(req.input),
        "glob": req.glob,
        "files": len(files),
        "columns": req.columns,
        "config": req.cfg.to_dict(),
        "grid": grid.to_dict(),
        "library_versions": {
            "duckdb": duckdb.__version__,
            "pyarrow": pa.__version__,
            "numpy": np.__version__,
        },
    }


def _recorded_stages(run: Run) -> dict[str, Any]:
    """Return the stage entries of the previous manifest (none if it is missing or damaged)."""
    try:
        stages = json.loads(run.manifest.read_text()).get("stages", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return stages if isinstance(stages, dict) else {}


def _kept(entry: Any, fp: str, files: tuple[Path, ...]) -> bool:
    """Return whether a stage may be skipped: its manifest entry and every one of its artifacts
    record fingerprint ``fp`` (a file of another ingest, or of none, means redo)."""
    if not isinstance(entry, dict) or not entry.get("done") or entry.get("fingerprint") != fp:
        return False
    return all(made_with(f) == fp for f in files)


def _data_grid(con: duckdb.DuckDBPyConnection, req: IngestRequest) -> Grid:
    """Return a grid over the data's own bbox, robust to the far-away garbage fixes of real data."""
    bbox = data_bbox(con)
    if bbox is None:
        raise schema.InputError(f"{req.input}: no parseable fix to take a bbox from")
    min_lon, min_lat, max_lon, max_lat = bbox
    if not (min_lon < max_lon and min_lat < max_lat):
        raise schema.InputError(
            f"{req.input}: the fixes span no area to put a grid on (lon {min_lon:g}..{max_lon:g}, "
            f"lat {min_lat:g}..{max_lat:g}); give --bbox"
        )
    rows, cols = parse_size(req.size)
    return Grid.from_bbox(bbox, rows=rows, cols=cols)


def _ttm_stage(
    con: duckdb.DuckDBPyConnection, run: Run, grid: Grid, cfg: IngestConfig, fp: str
) -> dict[str, Any]:
    """Write ttm.npz (recording ``fp``) and return the stage's manifest entry."""
    t = time.perf_counter()
    return ttm_entry(build_ttm(con, run.moves, grid, cfg), run, fp, since=t)


def ttm_entry(
    maps: TrafficMaps, run: Run, fp: str, *, since: float | None = None
) -> dict[str, Any]:
    """Write ``maps`` to ttm.npz (recording ``fp``) and return the ttm stage's manifest entry
    (``seconds`` from ``since``, a ``perf_counter`` value; by default the saving alone)."""
    t = time.perf_counter() if since is None else since
    maps.save(run.ttm, fingerprint=fp)
    return {
        "done": True,
        "seconds": time.perf_counter() - t,
        "days": len(maps.day),
        "slots": len(maps.slot_start),
        "coverage_by_slot": [  # no day with data: 0, never NaN (manifest.json is strict JSON)
            round(float(c), 4) if np.isfinite(c) else 0.0 for c in maps.coverage_by_slot()
        ],
        "entries_with_data": int((maps.count > 0).sum()),
    }


def _demos_stage(con: duckdb.DuckDBPyConnection, run: Run, fp: str) -> dict[str, Any]:
    """Write demos.parquet (recording ``fp``) and return the stage's manifest entry."""
    t = time.perf_counter()
    n = write_demos(con, run.moves, run.trips, run.demos, fingerprint=fp)
    return {"done": True, "seconds": time.perf_counter() - t, "rows": n}


@dataclass
class CleanStage:
    """The clean stage: ``src`` -> points, rejects, trips and moves, with row accounting.

    SQL rejects go straight from DuckDB to a Parquet part; the sorted rest streams through
    :func:`process_vehicles` in batches of whole vehicles into one background sink per table;
    the two reject parts are merged at the end.
    """

    con: duckdb.DuckDBPyConnection
    src: Source
    grid: Grid
    cfg: IngestConfig
    run: Run
    fingerprint: str  # recorded in each of the four tables
    progress: Progress | None
    batch_rows: int
    open_s: float = 0.0  # the time spent opening the input, counted in this stage
    read_s: float = 0.0  # of which reading the input into ``src`` (recorded as step "read")
    clock: Clock = field(default_factory=Clock)
    counts: Counts = field(default_factory=Counts)
    _tail_counted: int = 0  # the SQL rejects of the sorted stream counted in ``rows_in``

    def run_stage(self) -> dict[str, Any]:
        """Run the stage and return its manifest entry."""
        t_start = time.perf_counter()
        stream = self.src.by_vehicle
        total = self._by_vehicle(stream) if stream is not None else self._sorted_in_duckdb()
        if self.counts.rows_in != total:
            raise RuntimeError(
                f"internal accounting error: streamed {self.counts.rows_in} of {total} rows"
            )
        return {
            "done": True,
            "seconds": time.perf_counter() - t_start + self.open_s,
            "lines_skipped": stream.lines_skipped if stream is not None else self.src.lines_skipped,
            **self.counts.as_dict(),
            "timings_s": self._timings(),
        }

    def _timings(self) -> dict[str, float]:
        """Return the step timings; "read" adds the opening's reading of the input, and
        "read_cpu" is the CPU time of the stream's decompressing and parsing on other threads."""
        totals = self.clock.totals()
        totals["read"] = round(totals.get("read", 0.0) + self.read_s, 3)
        if self.src.by_vehicle is not None:
            totals["read_cpu"] = round(self.src.by_vehicle.scan_cpu_s, 3)
        return totals

    def _sorted_in_duckdb(self) -> int:
        """Any input: SQL rejects from DuckDB, the rest sorted by DuckDB and streamed through
        the batches, the two reject parts merged. Returns the number of input rows."""
        total = count_rows(self.con, "src")
        root = self.run.root
        sql_part, clean_part = root / ".rejects-sql.parquet", root / ".rejects-clean.parquet"
        tail = RejectTail(root / ".rejects-tail.parquet")
        batches = ((None, b) for b in self._batches(tail))
        self.write_batches(batches, clean_part, lambda: total, final_rejects=False)
        with self.clock("sql_rejects"):
            written = tail.copy(self.con, self.grid, self.src.files, sql_part)
        if written != tail.rows:
            raise RuntimeError(
                f"internal accounting error: {tail.rows} SQL rejects sorted, {written} written"
            )
        with self.clock("merge_rejects"):
            rejected = merge_rejects(
                self.con, [sql_part, clean_part], self.run.rejects, fingerprint=self.fingerprint
            )
            self.counts.rejected.update(rejected)
        return total

    def _by_vehicle(self, stream: VehicleStream) -> int:
        """Files that hold whole vehicles, read in vehicle order as the batches need them: per
        batch, the row checks and the time window in numpy, their rejects (in file order), then
        the rest sorted by time alone. The artifacts are those of :meth:`_sorted_in_duckdb` but
        for the rejects' order (each batch's row rejects come before its others). Returns the
        rows read."""
        done = [0]
        weight = sum(stream.weight) or 1

        def total() -> int:  # the rows read so far, scaled to every file's stored size
            return max(self.counts.rows_in, round(stream.rows * weight / max(done[0], 1)))

        self.write_batches(self._vehicle_batches(stream, done), self.run.rejects, total)
        return stream.rows

    def _vehicle_batches(
        self, stream: VehicleStream, done: list[int]
    ) -> Iterator[tuple[pa.Table | None, pa.Table]]:
        """Yield (SQL rejects, sorted candidates) of each batch of ``stream``; ``done[0]``
        counts the stored bytes read."""
        files = pa.array(self.src.files, pa.string())
        parts = stream.batches(min(self.batch_rows, BY_VEHICLE_BATCH_ROWS))
        while True:
            with self.clock("read"):  # parsing ahead (on other cores) and waiting for it
                batch = next(parts, None)
            if batch is None:
                return
            with self.clock("sql_rejects"):  # and the time window: no order needed either
                codes = [sql_reasons(p.rows, self.grid) for p in batch]
                add_window_codes(batch, codes, self.src, self.cfg)
                rejects = row_rejects_table(batch, codes, files, stream.names)
            with self.clock("sort"):
                cand = sorted_candidates(batch, codes, stream.names)
            done[0] += sum(stream.weight[p.fid] for p in batch)
            yield rejects, cand

    def write_batches(
        self,
        batches: Iterator[tuple[pa.Table | None, pa.Table]],
        rejects_path: Path,
        total: Callable[[], int],
        *,
        final_rejects: bool = True,
    ) -> None:
        """Process every (rejects, candidates) batch and write its tables (the rejects given
        and the batch's own to ``rejects_path``); count the rejects by reason unless they go
        to a part (``final_rejects`` False: a part that merge_rejects counts and stamps)."""
        files, fp = pa.array(self.src.files, pa.string()), self.fingerprint
        outputs = {
            "points": (self.run.points, schema.POINTS_SCHEMA),
            "rejects": (rejects_path, schema.REJECTS_SCHEMA),
            "trips": (self.run.trips, schema.TRIPS_SCHEMA),
            "moves": (self.run.moves, schema.MOVES_SCHEMA),
        }
        with ExitStack() as stack:
            # One writer thread for the points (most of the bytes), one for the other three;
            # a sink's writes stay in order on its thread.
            pools = [stack.enter_context(ThreadPoolExecutor(max_workers=1)) for _ in range(2)]
            sinks = {
                name: stack.enter_context(
                    ParquetSink(
                        path,
                        sch,
                        pools[name == "points"],
                        fingerprint=fp if name != "rejects" or final_rejects else "",
                        dictionary=REJECTS_CODED if name == "rejects" else (),
                    )
                )
                for name, (path, sch) in outputs.items()
            }
            workers = stack.enter_context(ThreadPoolExecutor(max_workers=PROCESS_THREADS))
            pending: deque[tuple[pa.Table | None, pa.Table, Future[BatchResult]]] = deque()
            next_trip = 0
            for sql_rejects, batch in batches:
                job = workers.submit(
                    process_vehicles, batch, self.src, self.grid, self.cfg, files, 0
                )
                pending.append((sql_rejects, batch, job))
                while len(pending) > PROCESS_THREADS or (pending and pending[0][2].done()):
                    next_trip = self._write_batch(
                        *pending.popleft(), sinks, next_trip, total, final_rejects
                    )
            while pending:
                next_trip = self._write_batch(
                    *pending.popleft(), sinks, next_trip, total, final_rejects
                )
            self.clock.start("write_wait")  # the sinks finish their writes on leaving
        self.clock.stop()

    def _write_batch(
        self,
        sql_rejects: pa.Table | None,
        batch: pa.Table,
        job: Future[BatchResult],
        sinks: dict[str, ParquetSink],
        next_trip: int,
        total: Callable[[], int],
        final_rejects: bool,
    ) -> int:
        """Write one processed batch (its trips numbered from ``next_trip``), count it, and
        return the next batch's first trip id. Batches are written in stream order."""
        with self.clock("process"):  # waiting for the batch's worker
            result = job.result().from_trip(next_trip)
        rejects = [r for r in (sql_rejects, result.rejects) if r is not None]
        with self.clock("write_wait"):
            for r in rejects:
                sinks["rejects"].write(r)
            for name, table in result.tables().items():
                if name != "rejects":
                    sinks[name].write(table)
        self.counts.rows_in += len(batch) + (len(sql_rejects) if sql_rejects else 0)
        self.counts.add(result)
        if final_rejects:
            for r in rejects:
                self.counts.rejected.update(reason_counts(r))
        if self.progress:
            self.progress("rows", self.counts.rows_in, total())
        return next_trip + result.n_trips

    def _counted(
        self, tail: RejectTail, rows: Iterator[pa.RecordBatch]
    ) -> Iterator[pa.RecordBatch]:
        """Yield the candidates of ``rows`` (:meth:`RejectTail.split`), adding the rejected rows
        to ``rows_in`` as the tail takes them."""
        for rb in tail.split(rows):
            self.counts.rows_in += tail.rows - self._tail_counted
            self._tail_counted = tail.rows
            yield rb
        self.counts.rows_in += tail.rows - self._tail_counted
        self._tail_counted = tail.rows

    def _batches(self, tail: RejectTail) -> Iterator[pa.Table]:
        """Yield the sorted rows that passed the SQL checks in batches of whole vehicles, the
        rest to ``tail`` (counted in ``rows_in`` as they come); time the sort and the fetches."""
        with self.clock("sort"):
            rows = sorted_rows(
                self.con,
                self.grid,
                self.batch_rows,
                one_file=len(self.src.files) == 1,
                null_columns=self.src.null_columns,
                rejects=True,
            )
            stream = whole_vehicles(self._counted(tail, rows))
            batch = next(stream, None)
        while batch is not None:
            yield batch
            with self.clock("fetch"):
                batch = next(stream, None)
