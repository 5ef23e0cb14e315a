"""The ingest job: raw input -> RUN/ points, rejects, trips, moves, ttm.npz, demos, manifest.

Stages (each skipped on a re-run when its inputs and settings are unchanged, so an interrupted
ingest resumes at the first unfinished stage):

1. ``clean``: DuckDB parses the input and sorts it by (vehicle, time); the sorted stream is read
   in batches of whole vehicles, and each batch is cleaned, split into trips and matched to the
   grid with vectorised numpy (:mod:`trajectories.clean`, :mod:`trajectories.trips`,
   :mod:`matching`). Writes points, rejects, trips and moves.
2. ``ttm``: moves -> ttm.npz (:mod:`traffic`).
3. ``demos``: moves + trips -> demos.parquet (:mod:`demos`).
"""

from __future__ import annotations

import json
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cabbie import __version__
from cabbie.db import connect, first_row, literal, scalar
from cabbie.grid import Grid, local_metres, parse_size
from cabbie.ingest import schema
from cabbie.ingest.clean import (
    duplicate_masks,
    fast_after_removal,
    fast_segments,
    speed_spikes,
    window_masks,
)
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.demos import write_demos
from cabbie.ingest.matching import Visits, cell_visits, moves_from_visits, visits_per_trip
from cabbie.ingest.readers import Source, open_source
from cabbie.ingest.trips import segment_trips
from cabbie.ingest.ttm import build_ttm
from cabbie.progress import Progress
from cabbie.run import (
    DEMOS,
    MANIFEST,
    MOVES,
    POINTS,
    REJECTS,
    TRIPS,
    TTM,
    atomic_path,
    write_json,
)
from cabbie.timezone import local_to_utc, utc_offsets

_REASON_CODE = {r: i for i, r in enumerate(schema.REASONS)}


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

    def input_fingerprint(self) -> list[Any]:
        """Return (path, size, mtime) of the input files, to notice a changed input."""
        p = Path(self.input)
        files = sorted(p.rglob("*")) if p.is_dir() else [p]
        return [(str(f), f.stat().st_size, int(f.stat().st_mtime)) for f in files if f.is_file()]


def run_ingest(
    req: IngestRequest,
    *,
    force: bool = False,
    progress: Progress | None = None,
    batch_rows: int = 1_000_000,
) -> dict[str, Any]:
    """Run (or resume) the ingest and return the manifest it wrote."""
    out = Path(req.out)
    out.mkdir(parents=True, exist_ok=True)
    con = connect(out / ".duckdb_tmp")
    t0 = time.perf_counter()
    grid = Grid.from_spec(req.bbox, req.size) if req.bbox != "data" else None  # fail fast
    src = open_source(con, req.fmt, req.input, columns=req.columns)
    grid = grid or _data_grid(con, req)
    fp = req.cfg.fingerprint(req.fmt, req.columns, grid.to_dict(), req.input_fingerprint())
    old = _old_manifest(out)
    stages: dict[str, Any] = (
        old.get("stages", {}) if old.get("fingerprint") == fp and not force else {}
    )
    manifest: dict[str, Any] = {
        "cabbie_version": __version__,
        "fingerprint": fp,
        "format": req.fmt,
        "input": str(req.input),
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
    open_s = time.perf_counter() - t0
    if not _done(stages, "clean", out, POINTS, REJECTS, TRIPS, MOVES):
        stages = {"clean": _clean_stage(con, src, grid, req.cfg, out, progress, batch_rows)}
        stages["clean"]["seconds"] += open_s
    if not _done(stages, "ttm", out, TTM):
        t = time.perf_counter()
        maps = build_ttm(con, out / MOVES, grid, req.cfg)
        maps.save(out / TTM)
        stages["ttm"] = {
            "done": True,
            "seconds": time.perf_counter() - t,
            "days": len(maps.day),
            "slots": len(maps.slot_start),
            "coverage_by_slot": [round(float(c), 4) for c in maps.coverage_by_slot()],
            "entries_with_data": int((maps.count > 0).sum()),
        }
    if not _done(stages, "demos", out, DEMOS):
        t = time.perf_counter()
        n = write_demos(con, out / MOVES, out / TRIPS, out / DEMOS)
        stages["demos"] = {"done": True, "seconds": time.perf_counter() - t, "rows": n}
    manifest["stages"] = stages
    write_json(out / MANIFEST, manifest)
    con.close()
    return manifest


def _old_manifest(out: Path) -> dict[str, Any]:
    try:
        data: dict[str, Any] = json.loads((out / MANIFEST).read_text())
        return data
    except (OSError, ValueError):
        return {}


def _done(stages: dict[str, Any], name: str, out: Path, *files: str) -> bool:
    return bool(stages.get(name, {}).get("done")) and all((out / f).exists() for f in files)


def _data_grid(con: duckdb.DuckDBPyConnection, req: IngestRequest) -> Grid:
    """Return a grid over the data's own bbox, robust to the far-away garbage fixes of real data."""
    row = first_row(
        con,
        """
        SELECT quantile_cont(lon, 0.001), quantile_cont(lat, 0.001),
               quantile_cont(lon, 0.999), quantile_cont(lat, 0.999)
        FROM src WHERE reason IS NULL AND NOT (lon = 0 AND lat = 0)
          AND abs(lon) <= 180 AND abs(lat) <= 90
    """,
    )
    if row is None or row[0] is None:
        raise schema.InputError(f"{req.input}: no parseable fix to take a bbox from")
    rows, cols = parse_size(req.size)
    return Grid.from_bbox(row, rows=rows, cols=cols)


# --------------------------------------------------------------------------- the clean stage


def _checked(grid: Grid) -> str:
    """SQL over ``src`` adding the row-level reject reasons that need no ordering."""
    lo, hi = schema.MIN_EPOCH_S, schema.MAX_EPOCH_S
    return f"""
        SELECT fid, line, vehicle, t, lon, lat, occupied, trip_key, raw,
            CASE
              WHEN reason IS NOT NULL THEN reason
              WHEN vehicle IS NULL OR t IS NULL OR lon IS NULL OR lat IS NULL THEN 'unparseable'
              WHEN isnan(t) OR t < {lo} OR t >= {hi} THEN 'invalid_time'
              WHEN isnan(lon) OR isnan(lat) OR abs(lon) > 180 OR abs(lat) > 90
                   OR (lon = 0 AND lat = 0) THEN 'invalid_coordinate'
              WHEN lon < {grid.min_lon} OR lon > {grid.max_lon}
                   OR lat < {grid.min_lat} OR lat > {grid.max_lat} THEN 'outside_bbox'
            END AS reason
        FROM src
    """


def _stream(con: duckdb.DuckDBPyConnection, grid: Grid, batch_rows: int) -> pa.RecordBatchReader:
    """Return the rows that passed the SQL checks, sorted by vehicle and time.

    Only these rows are sorted, and without the columns that only rejects need.
    """
    return con.sql(f"""
        SELECT fid, line, vehicle, t, lon, lat, occupied, trip_key FROM ({_checked(grid)})
        WHERE reason IS NULL ORDER BY vehicle, t, fid, line
    """).to_arrow_reader(batch_rows)


def _clean_stage(
    con: duckdb.DuckDBPyConnection,
    src: Source,
    grid: Grid,
    cfg: IngestConfig,
    out: Path,
    progress: Progress | None,
    batch_rows: int,
) -> dict[str, Any]:
    t_start = time.perf_counter()
    total = int(scalar(con, "SELECT count(*) FROM src"))
    counts = _Counts()
    files = pa.array(src.files, pa.string())
    clock = _Clock()
    sql_part, clean_part = out / ".rejects-sql.parquet", out / ".rejects-clean.parquet"
    with clock("sql_rejects"):
        _copy_sql_rejects(con, grid, src.files, sql_part)
        done = counts.rows_in = int(
            scalar(con, f"SELECT count(*) FROM read_parquet({literal(sql_part)})")
        )
    with ExitStack() as stack:
        pool = stack.enter_context(ThreadPoolExecutor(max_workers=1))
        writers = {
            name: stack.enter_context(_ParquetSink(path, sch, pool))
            for name, path, sch in (
                (POINTS, out / POINTS, schema.POINTS_SCHEMA),
                (REJECTS, clean_part, schema.REJECTS_SCHEMA),
                (TRIPS, out / TRIPS, schema.TRIPS_SCHEMA),
                (MOVES, out / MOVES, schema.MOVES_SCHEMA),
            )
        }
        next_trip = 0
        with clock("sort"):
            stream = _whole_vehicles(_stream(con, grid, batch_rows))
            batch = next(stream, None)
        while batch is not None:
            with clock("process"):
                result = process_vehicles(batch, src, grid, cfg, files, next_trip)
            next_trip += result.n_trips
            with clock("write_wait"):
                for name, table in result.tables().items():
                    writers[name].write(table)
            counts.rows_in += len(batch)
            counts.add(result)
            done += len(batch)
            if progress:
                progress("rows", done, total)
            with clock("fetch"):
                batch = next(stream, None)
        clock.start("write_wait")
    clock.stop()
    with clock("merge_rejects"):
        counts.rejected.update(_merge_rejects(con, [sql_part, clean_part], out / REJECTS))
    if counts.rows_in != total:
        raise RuntimeError(f"internal accounting error: streamed {counts.rows_in} of {total} rows")
    return {
        "done": True,
        "seconds": time.perf_counter() - t_start,
        "lines_skipped": src.lines_skipped,
        **counts.as_dict(),
        "timings_s": clock.totals(),
    }


class _Clock:
    """Wall-clock seconds spent per named step (recorded in the manifest)."""

    def __init__(self) -> None:
        self._totals: dict[str, float] = {}
        self._open: tuple[str, float] | None = None

    def start(self, name: str) -> None:
        self.stop()
        self._open = (name, time.perf_counter())

    def stop(self) -> None:
        if self._open is not None:
            name, t = self._open
            self._totals[name] = self._totals.get(name, 0.0) + time.perf_counter() - t
            self._open = None

    def __call__(self, name: str) -> _Clock:
        self.start(name)
        return self

    def __enter__(self) -> _Clock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def totals(self) -> dict[str, float]:
        return {k: round(v, 3) for k, v in self._totals.items()}


class _ParquetSink:
    """A Parquet writer to a temporary file, renamed onto ``path`` when the block succeeds.

    Writes run on ``pool`` (one background thread shared by all sinks, so they keep their
    order): Arrow releases the GIL while encoding, so writing overlaps the next batch's numpy
    work on the second core. At most two writes are in flight per sink, which bounds memory.
    """

    def __init__(self, path: Path, sch: pa.Schema, pool: ThreadPoolExecutor) -> None:
        self.path, self.schema, self._pool = path, sch, pool
        self._ctx = atomic_path(path)
        self._pending: list[Future[None]] = []

    def __enter__(self) -> _ParquetSink:
        tmp = self._ctx.__enter__()
        strings = [
            f.name
            for f in self.schema
            if pa.types.is_string(f.type) or pa.types.is_dictionary(f.type)
        ]
        floats = {f.name: "BYTE_STREAM_SPLIT" for f in self.schema if pa.types.is_floating(f.type)}
        self._writer = pq.ParquetWriter(
            tmp, self.schema, compression="zstd", use_dictionary=strings, column_encoding=floats
        )
        return self

    def write(self, table: pa.Table) -> None:
        if not len(table):
            return
        table = table.select(self.schema.names).cast(self.schema)
        while len(self._pending) >= 2:
            self._pending.pop(0).result()
        self._pending.append(self._pool.submit(self._writer.write_table, table))

    def __exit__(self, *exc: object) -> None:
        try:
            for f in self._pending:
                f.result()
        finally:
            self._writer.close()
            self._ctx.__exit__(*exc)  # type: ignore[arg-type]


def _whole_vehicles(reader: pa.RecordBatchReader) -> Iterator[pa.Table]:
    """Re-cut a stream sorted by vehicle into tables that each hold whole vehicles."""
    carry: pa.Table | None = None
    for rb in reader:
        table = pa.Table.from_batches([rb])
        if carry is not None:
            table = pa.concat_tables([carry, table])
        veh = table.column("vehicle")
        same = pc.equal(veh, veh[len(veh) - 1]).to_numpy(zero_copy_only=False)
        cut = int(np.argmax(same))  # the last vehicle may go on in the next batch
        carry = table.slice(cut)
        if cut:
            yield table.slice(0, cut).combine_chunks()
    if carry is not None and len(carry):
        yield carry.combine_chunks()


def _ms(t: np.ndarray) -> pa.Array:
    return pa.array(np.round(t * 1000).astype(np.int64), pa.timestamp("ms", tz="UTC"))


def _as_str(arr: pa.Array | pa.ChunkedArray) -> pa.Array:
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if pa.types.is_dictionary(arr.type):
        arr = arr.dictionary_decode()
    return pc.cast(arr, pa.string())


def _copy_sql_rejects(
    con: duckdb.DuckDBPyConnection, grid: Grid, files: list[str], path: Path
) -> None:
    """Write the rows rejected by SQL checks straight from DuckDB (never through Python)."""
    con.register(
        "files",
        pa.table(
            {"fid": pa.array(range(len(files)), pa.int32()), "source": pa.array(files, pa.string())}
        ),
    )
    con.sql(f"""
        COPY (
            SELECT f.source, c.line::BIGINT AS line, CAST(c.vehicle AS VARCHAR) AS vehicle_id,
                   CASE WHEN c.t BETWEEN -1e11 AND 1e11 THEN to_timestamp(c.t) END AS ts,
                   c.lon, c.lat, c.raw, c.reason
            FROM ({_checked(grid)}) c LEFT JOIN files f USING (fid)
            WHERE c.reason IS NOT NULL
        ) TO {literal(path)} (FORMAT parquet, COMPRESSION zstd)
    """)


def _merge_rejects(con: duckdb.DuckDBPyConnection, parts: list[Path], out: Path) -> dict[str, int]:
    """Concatenate the reject parts into ``out`` (atomically) and return counts by reason."""
    union = " UNION ALL ".join(
        f"SELECT source, line, vehicle_id, ts::TIMESTAMPTZ AS ts, lon, lat, raw, reason "
        f"FROM read_parquet({literal(p)})"
        for p in parts
    )
    with atomic_path(out) as tmp:
        con.sql(f"COPY ({union}) TO {literal(tmp)} (FORMAT parquet, COMPRESSION zstd)")
    for p in parts:
        p.unlink()
    rows = con.sql(f"SELECT reason, count(*) FROM read_parquet({literal(out)}) GROUP BY 1")
    return {str(r): int(n) for r, n in rows.fetchall()}


@dataclass
class ChunkResult:
    """Output of :func:`process_vehicles` for one batch of whole vehicles."""

    points: pa.Table
    rejects: pa.Table
    trips: pa.Table
    moves: pa.Table
    n_trips: int
    stats: Counter[str]

    def tables(self) -> dict[str, pa.Table]:
        return {POINTS: self.points, REJECTS: self.rejects, TRIPS: self.trips, MOVES: self.moves}


def process_vehicles(
    cand: pa.Table,
    src: Source,
    grid: Grid,
    cfg: IngestConfig,
    files: pa.Array,
    first_trip: int,
) -> ChunkResult:
    """Clean, segment and match one batch of whole vehicles sorted by (vehicle, time).

    ``cand`` holds the rows that passed the row-level checks in SQL (one chunk per column).
    Returns the kept points,
    the rows rejected here, the kept trips (ids from ``first_trip``) and their moves.
    """
    n = len(cand)
    veh = cand.column("vehicle")
    vid = np.zeros(n, dtype=np.int64)
    if n > 1:
        vid[1:] = np.cumsum(
            pc.not_equal(veh.slice(1), veh.slice(0, n - 1)).to_numpy(zero_copy_only=False)
        )
    t = cand.column("t").to_numpy(zero_copy_only=False).astype(np.float64)
    if src.time_is_local:
        local = t
        t = local_to_utc(local, cfg.tz)
    else:
        local = t + utc_offsets(t, cfg.tz)
    lon = cand.column("lon").to_numpy(zero_copy_only=False)
    lat = cand.column("lat").to_numpy(zero_copy_only=False)

    code = np.full(n, -1, dtype=np.int8)
    not_weekday, outside_hours = window_masks(local, cfg)
    code[not_weekday] = _REASON_CODE[schema.NOT_WEEKDAY]
    code[outside_hours] = _REASON_CODE[schema.OUTSIDE_HOURS]
    alive = np.flatnonzero(code < 0)
    dup, conflict = duplicate_masks(vid[alive], t[alive], lon[alive], lat[alive])
    code[alive[dup]] = _REASON_CODE[schema.DUPLICATE]
    code[alive[conflict]] = _REASON_CODE[schema.TIME_CONFLICT]
    alive = np.flatnonzero(code < 0)
    x, y = local_metres(lon, lat, lat0=(grid.min_lat + grid.max_lat) / 2)
    av, at, ax, ay = vid[alive], t[alive], x[alive], y[alive]
    fast = fast_segments(av, at, ax, ay, cfg.max_speed_kmh)
    spikes = speed_spikes(av, at, ax, ay, cfg.max_speed_kmh, fast=fast)
    code[alive[spikes]] = _REASON_CODE[schema.SPEED_JUMP]
    kept_alive = np.flatnonzero(~spikes)  # positions within ``alive``
    fast = fast_after_removal(fast, kept_alive, av, at, ax, ay, cfg.max_speed_kmh)
    keep = alive[kept_alive]

    occupied = None
    occ_col = cand.column("occupied")
    if occ_col.null_count < n:  # the source has an occupancy flag
        occupied = pc.fill_null(occ_col, False).to_numpy(zero_copy_only=False)[keep]
    trip_key = None
    key_col = cand.column("trip_key")
    if key_col.null_count < n:
        trip_key = pc.dictionary_encode(pc.fill_null(key_col, "")).combine_chunks().indices
        trip_key = trip_key.to_numpy(zero_copy_only=False).astype(np.int64)[keep]
    kt, klon, klat = t[keep], lon[keep], lat[keep]
    trip_no = segment_trips(
        vid[keep], kt, x[keep], y[keep], cfg, occupied=occupied, trip_key=trip_key, fast=fast
    )

    in_trip = np.flatnonzero(trip_no >= 0)
    y, x = grid.to_continuous(klon[in_trip], klat[in_trip])
    visits = cell_visits(trip_no[in_trip], kt[in_trip], y, x)
    n_raw = int(trip_no.max()) + 1 if len(trip_no) else 0
    n_cells = visits_per_trip(visits, n_raw)
    good = n_cells >= cfg.min_cells
    new_id = np.where(good, first_trip + np.cumsum(good) - 1, -1)
    trip_id = np.where(trip_no >= 0, new_id[np.maximum(trip_no, 0)], -1)
    stats: Counter[str] = Counter(trips_too_short=int((~good).sum()))

    # Points: every kept row, with its trip (NULL if in no kept trip).
    # Vehicle ids become text once per vehicle, not once per fix: a dictionary column.
    names = _as_str(veh.take(pa.array(np.flatnonzero(np.diff(vid, prepend=-1)))))
    kveh = pa.DictionaryArray.from_arrays(pa.array(vid[keep], pa.int32()), names)
    points = pa.table(
        {
            "vehicle_id": kveh,
            "ts": _ms(kt),
            "lon": klon,
            "lat": klat,
            "occupied": pa.array(occupied)
            if occupied is not None
            else pa.nulls(len(keep), pa.bool_()),
            "trip_id": pa.array(trip_id, pa.int64(), mask=trip_id < 0),
        }
    )
    stats["fixes_in_trips"] = int((trip_id >= 0).sum())
    rej = np.flatnonzero(code >= 0)
    rejects = pa.table(
        {
            "source": files.take(cand.column("fid").take(pa.array(rej))),
            "line": cand.column("line").take(pa.array(rej)),
            "vehicle_id": names.take(pa.array(vid[rej])),
            "ts": _ms(t[rej]),
            "lon": lon[rej],
            "lat": lat[rej],
            "raw": pa.nulls(len(rej), pa.string()),
            "reason": pa.array(np.asarray(schema.REASONS, dtype=object)[code[rej]], pa.string()),
        }
    )

    # Moves of the kept trips, with local day and slot of the time the cell was entered.
    mv = moves_from_visits(visits)
    mkeep = good[mv.trip]
    m_t = mv.t_enter[mkeep]
    m_day, m_slot = _day_slot(m_t, cfg)
    moves = pa.table(
        {
            "trip_id": new_id[mv.trip[mkeep]],
            "step": mv.step[mkeep].astype(np.int32),
            "t_enter": _ms(m_t),
            "day": m_day,
            "slot": m_slot,
            "row": mv.row[mkeep].astype(np.int16),
            "col": mv.col[mkeep].astype(np.int16),
            "direction": mv.direction[mkeep],
            "traverse_s": pa.array(mv.traverse_s[mkeep], mask=np.isnan(mv.traverse_s[mkeep])),
        }
    )
    trips = _trips_table(trip_no, trip_id, kt, kveh, key_col, keep, visits, good, n_cells, cfg)
    return ChunkResult(points, rejects, trips, moves, int(good.sum()), stats)


def _day_slot(t_utc: np.ndarray, cfg: IngestConfig) -> tuple[pa.Array, pa.Array]:
    local = t_utc + utc_offsets(t_utc, cfg.tz)
    day = np.floor(local / 86400)
    sod = local - day * 86400
    slot = np.clip((sod - cfg.hours[0] * 3600) // cfg.slot_s, 0, cfg.n_slots - 1)
    return pa.array(day.astype(np.int32), pa.date32()), pa.array(slot.astype(np.int16))


def _trips_table(
    trip_no: np.ndarray,
    trip_id: np.ndarray,
    kt: np.ndarray,
    kveh: pa.Array,
    key_col: pa.ChunkedArray,
    keep: np.ndarray,
    visits: Visits,
    good: np.ndarray,
    n_cells: np.ndarray,
    cfg: IngestConfig,
) -> pa.Table:
    in_trip = np.flatnonzero(trip_id >= 0)
    ids = trip_id[in_trip]
    first = in_trip[np.concatenate(([True], ids[1:] != ids[:-1]))] if len(ids) else in_trip
    last = in_trip[np.concatenate((ids[1:] != ids[:-1], [True]))] if len(ids) else in_trip
    n_fixes = last - first + 1
    # First and last visit of each kept trip number (visits are ordered by trip number).
    vt = visits.trip
    v_first = np.flatnonzero(np.concatenate(([True], vt[1:] != vt[:-1]))) if len(vt) else vt
    v_last = np.flatnonzero(np.concatenate((vt[1:] != vt[:-1], [True]))) if len(vt) else vt
    kept_trip_no = np.flatnonzero(good)
    order = np.searchsorted(vt[v_first], kept_trip_no)
    vf, vl = v_first[order], v_last[order]
    start, end = kt[first], kt[last]
    day, slot = _day_slot(start, cfg)
    return pa.table(
        {
            "trip_id": trip_id[first],
            "vehicle_id": _as_str(kveh.take(pa.array(first))),
            "source_trip": pc.cast(key_col, pa.string()).take(pa.array(keep[first])),
            "start": _ms(start),
            "end": _ms(end),
            "day": day,
            "slot": slot,
            "origin_row": visits.row[vf].astype(np.int16),
            "origin_col": visits.col[vf].astype(np.int16),
            "dest_row": visits.row[vl].astype(np.int16),
            "dest_col": visits.col[vl].astype(np.int16),
            "duration_s": end - start,
            "n_fixes": n_fixes.astype(np.int32),
            "n_cells": n_cells[good].astype(np.int32),
        }
    )


class _Counts:
    """Row accounting across batches: rows_in == rows_kept + sum(rejected)."""

    def __init__(self) -> None:
        self.rows_in = 0
        self.rows_kept = 0
        self.trips = 0
        self.moves = 0
        self.rejected: Counter[str] = Counter()
        self.stats: Counter[str] = Counter()

    def add(self, r: ChunkResult) -> None:
        self.rows_kept += len(r.points)
        self.trips += len(r.trips)
        self.moves += len(r.moves)
        self.stats.update(r.stats)

    def as_dict(self) -> dict[str, Any]:
        rejected = {r: self.rejected[r] for r in schema.REASONS if self.rejected[r]}
        return {
            "rows_in": self.rows_in,
            "rows_kept": self.rows_kept,
            "rows_rejected": sum(rejected.values()),
            "rejected": rejected,
            "trips": self.trips,
            "moves": self.moves,
            **dict(self.stats),
        }
