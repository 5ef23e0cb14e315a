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

import json
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa

from cabbie import __version__
from cabbie.db import connect
from cabbie.grid import Grid, parse_size
from cabbie.ingest import schema
from cabbie.ingest.batch import Counts, process_vehicles, whole_vehicles
from cabbie.ingest.clock import Clock
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.demos import write_demos
from cabbie.ingest.readers import Source, input_paths, open_source
from cabbie.ingest.sink import ParquetSink
from cabbie.ingest.sql import copy_sql_rejects, count_rows, data_bbox, merge_rejects, sorted_rows
from cabbie.ingest.ttm import build_ttm
from cabbie.progress import Progress
from cabbie.run import Run, made_with, write_json


@dataclass
class IngestRequest:
    """Everything that determines an ingest's output (and so its resume fingerprint)."""

    fmt: str
    input: Path
    out: Path
    bbox: str = "beijing-4th-ring"  # a preset, 'minlon,minlat,maxlon,maxlat', or 'data'
    size: str = "20x20"
    columns: dict[str, str] = field(default_factory=dict)
    cfg: IngestConfig = field(default_factory=IngestConfig)
    glob: bool = False  # ``input`` is a pattern (--glob); otherwise it is read literally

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
    _prepare_out(run.root)
    con = connect(run.root / ".duckdb_tmp")
    t0 = time.perf_counter()
    grid = Grid.from_spec(req.bbox, req.size) if req.bbox != "data" else None  # fail fast
    src = open_source(con, req.fmt, req.input, columns=req.columns, glob=req.glob)
    grid = grid or _data_grid(con, req)
    manifest = _manifest(req, src, grid)
    fp = manifest["fingerprint"]
    old = {} if force else _recorded_stages(run)
    open_s = time.perf_counter() - t0
    stages: dict[str, Any] = {}
    manifest["stages"] = stages
    clean = CleanStage(con, src, grid, req.cfg, run, fp, progress, batch_rows, open_s=open_s)
    runners: dict[str, Callable[[], dict[str, Any]]] = {
        "clean": clean.run_stage,
        "ttm": lambda: _ttm_stage(con, run, grid, req.cfg, fp),
        "demos": lambda: _demos_stage(con, run, fp),
    }
    redo = False  # once a stage is redone, every later one is too (it reads what changed)
    for name, files in stage_artifacts(run).items():
        redo = redo or not _kept(old.get(name), fp, files)
        stages[name] = {**runners[name](), "fingerprint": fp} if redo else old[name]
        write_json(run.manifest, manifest)  # after each stage: it never claims more than is done
    con.close()
    return manifest


def stage_artifacts(run: Run) -> dict[str, tuple[Path, ...]]:
    """Return each ingest stage's artifacts, in the order the stages run."""
    return {
        "clean": (run.points, run.rejects, run.trips, run.moves),
        "ttm": (run.ttm,),
        "demos": (run.demos,),
    }


def _prepare_out(root: Path) -> None:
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


def _manifest(req: IngestRequest, src: Source, grid: Grid) -> dict[str, Any]:
    """Return the manifest's head: what was read, with which settings, and its fingerprint."""
    extra = [req.fmt, req.columns, grid.to_dict(), req.input_fingerprint()]
    fp = req.cfg.fingerprint(*extra, *(["glob"] if req.glob else []))
    return {
        "cabbie_version": __version__,
        "fingerprint": fp,
        "format": req.fmt,
        "input": str(req.input),
        "glob": req.glob,
        "files": len(src.files),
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
    rows, cols = parse_size(req.size)
    return Grid.from_bbox(bbox, rows=rows, cols=cols)


def _ttm_stage(
    con: duckdb.DuckDBPyConnection, run: Run, grid: Grid, cfg: IngestConfig, fp: str
) -> dict[str, Any]:
    """Write ttm.npz (recording ``fp``) and return the stage's manifest entry."""
    t = time.perf_counter()
    maps = build_ttm(con, run.moves, grid, cfg)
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
    clock: Clock = field(default_factory=Clock)
    counts: Counts = field(default_factory=Counts)

    def run_stage(self) -> dict[str, Any]:
        """Run the stage and return its manifest entry."""
        t_start = time.perf_counter()
        total = count_rows(self.con, "src")
        root = self.run.root
        sql_part, clean_part = root / ".rejects-sql.parquet", root / ".rejects-clean.parquet"
        with self.clock("sql_rejects"):
            self.counts.rows_in = copy_sql_rejects(self.con, self.grid, self.src.files, sql_part)
        self._write_batches(clean_part, total)
        with self.clock("merge_rejects"):
            rejected = merge_rejects(
                self.con, [sql_part, clean_part], self.run.rejects, fingerprint=self.fingerprint
            )
            self.counts.rejected.update(rejected)
        if self.counts.rows_in != total:
            raise RuntimeError(
                f"internal accounting error: streamed {self.counts.rows_in} of {total} rows"
            )
        return {
            "done": True,
            "seconds": time.perf_counter() - t_start + self.open_s,
            "lines_skipped": self.src.lines_skipped,
            **self.counts.as_dict(),
            "timings_s": self.clock.totals(),
        }

    def _write_batches(self, rejects_part: Path, total: int) -> None:
        """Process every batch and write its tables (the batch's rejects to ``rejects_part``)."""
        files, fp = pa.array(self.src.files, pa.string()), self.fingerprint
        outputs = {
            "points": (self.run.points, schema.POINTS_SCHEMA),
            "rejects": (rejects_part, schema.REJECTS_SCHEMA),
            "trips": (self.run.trips, schema.TRIPS_SCHEMA),
            "moves": (self.run.moves, schema.MOVES_SCHEMA),
        }
        with ExitStack() as stack:
            pool = stack.enter_context(ThreadPoolExecutor(max_workers=1))
            sinks = {
                name: stack.enter_context(
                    ParquetSink(path, sch, pool, fingerprint="" if name == "rejects" else fp)
                )
                for name, (path, sch) in outputs.items()
            }
            next_trip = 0
            for batch in self._batches():
                with self.clock("process"):
                    result = process_vehicles(
                        batch, self.src, self.grid, self.cfg, files, next_trip
                    )
                next_trip += result.n_trips
                with self.clock("write_wait"):
                    for name, table in result.tables().items():
                        sinks[name].write(table)
                self.counts.rows_in += len(batch)
                self.counts.add(result)
                if self.progress:
                    self.progress("rows", self.counts.rows_in, total)
            self.clock.start("write_wait")  # the sinks finish their writes on leaving
        self.clock.stop()

    def _batches(self) -> Iterator[pa.Table]:
        """Yield the sorted rows in batches of whole vehicles, timing the sort and the fetches."""
        with self.clock("sort"):
            stream = whole_vehicles(sorted_rows(self.con, self.grid, self.batch_rows))
            batch = next(stream, None)
        while batch is not None:
            yield batch
            with self.clock("fetch"):
                batch = next(stream, None)
