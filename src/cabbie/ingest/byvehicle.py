"""An input streamed file by file, grouped by vehicle: the clean stage's way past the sort.

When every input file holds whole vehicles (Cabspotting: one file per cab), a reader can hand
the clean stage its files in vehicle order (the order of DuckDB's ``ORDER BY vehicle``; a
vehicle's files in file order) as a :class:`VehicleStream`. The clean stage then only sorts
each vehicle by time, in numpy, instead of sorting the whole input in DuckDB: a stable sort by
(vehicle, time) of these rows is exactly ``ORDER BY vehicle, t, fid, line``, so the stream of
batches, and every artifact but the order of the rejects, is the same. Files are parsed as the
clean stage pulls them, a few ahead on other cores, and dropped once processed, so memory holds
a batch, not the input: on this machine fresh memory costs more time than parsing does.

:func:`sql_reasons` is the numpy twin of :func:`cabbie.ingest.sql.checked`'s row checks;
``tests/test_textscan.py`` runs both paths on the same rows and requires the same artifacts.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import duckdb
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.grid import Grid
from cabbie.ingest import schema
from cabbie.ingest.tables import REASON_TEXT, coded

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Int8Array = npt.NDArray[np.int8]

REASON_CODE = {r: i for i, r in enumerate(schema.REASONS)}
_NUMERIC = ("t", "lon", "lat")


@dataclass
class FileRows:
    """One file's rows in line order, in the columns of ``src`` (its vehicle is the file's)."""

    line: IntArray
    t: FloatArray  # NaN where NULL (``null`` says where)
    lon: FloatArray
    lat: FloatArray
    occupied: Int8Array  # 1, 0, or -1 for NULL
    null: dict[str, BoolArray]  # t, lon, lat: which values are NULL (absent: none)
    raw: list[str | None]  # per row, or [] when no row has raw text
    reason: Int8Array  # code into schema.REASONS, -1: parsed
    skipped: int = 0  # blank lines (not rows)

    def __len__(self) -> int:
        return len(self.line)


@dataclass
class Part:
    """A file's rows with its file id and vehicle number (the vehicle's rank in the names)."""

    fid: int
    vehicle: int
    rows: FileRows


@dataclass
class VehicleStream:
    """An input's files, read in vehicle order (see the module docstring).

    ``scan(fid)`` reads file ``fid`` on a worker thread (it must release the GIL to gain
    anything); ``finish(fid, scanned)`` turns that into its rows on the calling thread (where
    DuckDB may be used). ``vehicle_of[fid]`` is the file's vehicle number, its rank in
    ``names`` (sorted); ``weight[fid]`` its stored size, for progress estimates.
    """

    names: list[str]
    vehicle_of: list[int]
    weight: list[int]
    scan: Callable[[int], Any]
    finish: Callable[[int, Any], FileRows]
    workers: int = 1
    # Files read ahead: more than a batch's (a batch of 250,000 rows is about a dozen
    # Cabspotting files), so the workers keep reading while the main thread cleans a batch
    # instead of waiting for it to ask for the next. About 0.7 MB a Cabspotting file.
    ahead: int = 32
    rows: int = 0  # rows read so far
    lines_skipped: int = 0  # blank lines read so far
    scan_cpu_s: float = 0.0  # CPU seconds spent in ``scan`` so far, on every thread
    _cache: list[Part] | None = field(default=None, repr=False)

    @property
    def order(self) -> list[int]:
        """Return the file ids in vehicle order (a vehicle's files in file order)."""
        return sorted(range(len(self.vehicle_of)), key=lambda f: (self.vehicle_of[f], f))

    def parts(self) -> Iterator[Part]:
        """Yield every file's rows in vehicle order, parsing ahead on ``workers`` threads."""
        if self._cache is not None:
            yield from self._cache
            return
        order = self.order
        with ThreadPoolExecutor(max_workers=self.workers) as pool:
            queue: deque[tuple[int, Future[tuple[Any, float]]]] = deque()
            for fid in order:
                queue.append((fid, pool.submit(self._scan, fid)))
                if len(queue) > self.ahead:
                    yield self._finish(*queue.popleft())
            while queue:
                yield self._finish(*queue.popleft())

    def _scan(self, fid: int) -> tuple[Any, float]:
        """Run ``scan`` on a worker; return its result and the CPU seconds it took."""
        t = time.thread_time()
        return self.scan(fid), time.thread_time() - t

    def _finish(self, fid: int, future: Future[tuple[Any, float]]) -> Part:
        scanned, cpu_s = future.result()
        self.scan_cpu_s += cpu_s
        rows = self.finish(fid, scanned)
        self.rows += len(rows)
        self.lines_skipped += rows.skipped
        return Part(fid, self.vehicle_of[fid], rows)

    def materialise(self) -> None:
        """Read every file now and keep the rows (for the view ``src``)."""
        if self._cache is None:
            self._cache = list(self.parts())

    def table(self) -> pa.Table:
        """Return every row as Arrow, in the columns of ``schema.SOURCE_COLUMNS``."""
        self.materialise()
        chunks = [_part_table(p, self.names) for p in self._cache or [] if len(p.rows)]
        return pa.concat_tables(chunks) if chunks else _part_table(Part(0, 0, _empty()), [""])

    def batches(self, batch_rows: int) -> Iterator[list[Part]]:
        """Yield the parts in lists of whole vehicles of about ``batch_rows`` rows or more."""
        batch: list[Part] = []
        size = 0
        for part in self.parts():
            if batch and size >= batch_rows and part.vehicle != batch[-1].vehicle:
                yield batch
                batch, size = [], 0
            batch.append(part)
            size += len(part.rows)
        if batch:
            yield batch


def group_vehicles(vehicle_of_file: Sequence[str]) -> tuple[list[str], list[int]]:
    """Return the sorted vehicle names and each file's vehicle number in them."""
    names = sorted(set(vehicle_of_file))
    rank = {name: i for i, name in enumerate(names)}
    return names, [rank[v] for v in vehicle_of_file]


def _empty() -> FileRows:
    z = np.zeros(0)
    return FileRows(z.astype(np.int64), z, z, z, z.astype(np.int8), {}, [], z.astype(np.int8))


def _part_table(part: Part, names: list[str]) -> pa.Table:
    """Return one part's rows as Arrow, sharing its arrays; the file's one id and one vehicle
    are runs (run-end encoded), not a value per row."""
    p = part.rows
    n = len(p)

    def nullable(name: str) -> pa.Array:
        values = getattr(p, name)
        return pa.array(values, mask=p.null[name]) if name in p.null else pa.array(values)

    def run(value: object, typ: pa.DataType) -> pa.Array:
        if not n:
            return pc.run_end_encode(pa.array([], typ), run_end_type=pa.int32())
        return pa.RunEndEncodedArray.from_arrays(pa.array([n], pa.int32()), pa.array([value], typ))

    def text(values: pa.Array) -> pa.Array:  # the same encoding as run()'s
        return pc.run_end_encode(values, run_end_type=pa.int32())

    unknown = p.occupied < 0
    reason = p.reason
    return pa.table(
        {
            "fid": run(part.fid, pa.int32()),
            "line": pa.array(p.line),
            "vehicle": run(names[part.vehicle], pa.string()),
            **{name: nullable(name) for name in _NUMERIC},
            "occupied": pa.array(p.occupied == 1, mask=unknown if unknown.any() else None),
            "trip_key": run(None, pa.string()),
            "raw": text(pa.array(p.raw, pa.string())) if p.raw else run(None, pa.string()),
            "reason": text(REASON_TEXT.take(pa.array(reason, mask=reason < 0)))
            if (reason >= 0).any()
            else run(None, pa.string()),
        }
    )


def register_src(con: duckdb.DuckDBPyConnection, stream: VehicleStream) -> None:
    """Read the whole stream and register view ``src`` (``schema.SOURCE_COLUMNS``) over it."""
    con.register("src_by_vehicle", stream.table())
    con.sql("""
        CREATE OR REPLACE TEMP VIEW src AS
        SELECT fid, line, vehicle, t, lon, lat, occupied, trip_key, raw, reason
        FROM src_by_vehicle
    """)


def sql_reasons(p: FileRows, grid: Grid) -> Int8Array:
    """Return each row's reason code from the row checks that need no order (-1: passed):
    the same checks, in the same order, as :func:`cabbie.ingest.sql.checked`."""
    code = p.reason.copy()
    t, lon, lat = p.t, p.lon, p.lat

    def mark(mask: BoolArray, reason: str) -> None:
        code[(code < 0) & mask] = REASON_CODE[reason]

    missing = np.zeros(len(p), dtype=bool)
    for mask in p.null.values():
        missing |= mask
    mark(missing, schema.UNPARSEABLE)
    with np.errstate(invalid="ignore"):
        mark(
            np.isnan(t) | (t < schema.MIN_EPOCH_S) | (t >= schema.MAX_EPOCH_S),
            schema.INVALID_TIME,
        )
        bad = np.isnan(lon) | np.isnan(lat) | (np.abs(lon) > 180) | (np.abs(lat) > 90)
        mark(bad | ((lon == 0) & (lat == 0)), schema.INVALID_COORDINATE)
        outside = (lon < grid.min_lon) | (lon > grid.max_lon)
        mark(outside | (lat < grid.min_lat) | (lat > grid.max_lat), schema.OUTSIDE_BBOX)
    return code


def row_rejects_table(
    parts: list[Part], codes: list[Int8Array], files: pa.Array, names: list[str]
) -> pa.Table:
    """Return the rows of ``parts`` rejected by ``codes`` (:func:`sql_reasons` and the time
    window), in file order, as :func:`cabbie.ingest.sql.copy_sql_rejects` and
    :func:`cabbie.ingest.tables.rejects_table` write them (``schema.REJECTS_SCHEMA``, the text
    columns coded as :func:`cabbie.ingest.tables.coded`)."""
    picked = [(parts[k], np.flatnonzero(codes[k] >= 0), codes[k]) for k in range(len(parts))]
    picked = sorted((x for x in picked if len(x[1])), key=lambda x: x[0].fid)

    def cat(get: Callable[[FileRows], np.ndarray], dtype: type = np.float64) -> np.ndarray:
        values = [get(p.rows)[rej] for p, rej, _ in picked]
        return np.concatenate(values) if values else np.zeros(0, dtype)

    def nullable(name: str) -> pa.Array:
        values = cat(lambda p: getattr(p, name))
        if not any(name in p.rows.null for p, _, _ in picked):
            return pa.array(values)
        return pa.array(values, mask=cat(lambda p: _null(p, name), bool))

    t = cat(lambda p: p.t)
    with np.errstate(invalid="ignore"):  # the SQL's CASE WHEN t BETWEEN -1e11 AND 1e11
        no_ts = cat(lambda p: _null(p, "t"), bool) | ~(np.abs(t) <= 1e11)
    ms = np.round(np.where(no_ts, 0, t) * 1000).astype(np.int64)
    sizes = [len(rej) for _, rej, _ in picked]
    # No raw text kept (every line well-formed): an all-null column, not a list of Nones.
    raw = pa.nulls(sum(sizes), pa.string())
    if any(p.rows.raw for p, _, _ in picked):
        text: list[str | None] = []
        for p, rej, _ in picked:
            text += [p.rows.raw[i] for i in rej.tolist()] if p.rows.raw else [None] * len(rej)
        raw = pa.array(text, pa.string())
    return pa.table(
        {
            "source": coded(np.repeat([p.fid for p, _, _ in picked], sizes), files),
            "line": cat(lambda p: p.line, np.int64),
            "vehicle_id": coded(
                np.repeat([p.vehicle for p, _, _ in picked], sizes), pa.array(names, pa.string())
            ),
            "ts": pa.array(ms, pa.timestamp("ms", tz="UTC"), mask=no_ts),
            "lon": nullable("lon"),
            "lat": nullable("lat"),
            "raw": raw,
            "reason": coded(
                np.concatenate([c[rej] for _, rej, c in picked] or [np.zeros(0, np.int8)]),
                REASON_TEXT,
            ),
        }
    )


def _null(p: FileRows, name: str) -> BoolArray:
    return p.null[name] if name in p.null else np.zeros(len(p), dtype=bool)


def sorted_candidates(parts: list[Part], codes: list[Int8Array], names: list[str]) -> pa.Table:
    """Return the rows of ``parts`` (whole vehicles, in vehicle then file order) that ``codes``
    keep, sorted by (vehicle, t, fid, line): the table that :func:`cabbie.ingest.sql.sorted_rows`
    streams (less the rows outside the time window, when ``codes`` has them). The sort is
    stable, so ties in time stay in (fid, line) order."""
    keeps = [np.flatnonzero(c < 0) for c in codes]

    def cat(get: Callable[[FileRows], np.ndarray]) -> np.ndarray:
        return np.concatenate([get(p.rows)[keep] for p, keep in zip(parts, keeps, strict=True)])

    sizes = [len(keep) for keep in keeps]
    v = np.repeat(np.array([p.vehicle for p in parts], dtype=np.int32), sizes)
    fid = np.repeat(np.array([p.fid for p in parts], dtype=np.int32), sizes)
    t = cat(lambda p: p.t)
    order = None
    if ((v[1:] == v[:-1]) & (t[1:] < t[:-1])).any():  # the files are mostly in time order
        order = np.lexsort((t, v))

    def arranged(a: np.ndarray) -> np.ndarray:
        return a if order is None else a[order]

    occupied = arranged(cat(lambda p: p.occupied))
    unknown = occupied < 0
    return pa.table(
        {
            "fid": arranged(fid),
            "line": arranged(cat(lambda p: p.line)),
            "vehicle": pa.DictionaryArray.from_arrays(arranged(v), names),
            "t": arranged(t),
            "lon": arranged(cat(lambda p: p.lon)),
            "lat": arranged(cat(lambda p: p.lat)),
            "occupied": pa.array(occupied == 1, mask=unknown if unknown.any() else None),
            "trip_key": pa.nulls(len(t), pa.string()),
        }
    )
