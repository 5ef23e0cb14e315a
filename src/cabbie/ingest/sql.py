"""The ingest's SQL over the view ``src``: row checks that need no ordering, the sorted stream,
the rejects written straight from DuckDB, and the data's own bounding box.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from cabbie.db import first_row, literal, scalar
from cabbie.grid import Grid
from cabbie.ingest import schema
from cabbie.run import FINGERPRINT_KEY, atomic_path


def checked(grid: Grid) -> str:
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


#: The columns of :func:`candidates`, in its order.
CANDIDATE_COLUMNS = ("fid", "line", "vehicle", "t", "lon", "lat", "occupied", "trip_key")
#: :func:`sorted_rows` with ``rejects``: the column of each row's SQL reject reason, an index
#: into ``schema.REASONS`` (NULL: a candidate; :data:`NEEDS_RAW`: see :func:`reason_code`).
CODE = "code"
#: The code of a rejected row that carries its input text (``raw``), which the sorted stream
#: does not: its rejects are then written by :func:`copy_sql_rejects` (a second scan).
NEEDS_RAW = -1


def reason_code() -> str:
    """SQL over :func:`checked`: the row's reject code (:data:`CODE`), NULL for a candidate."""
    cases = " ".join(f"WHEN {literal(r)} THEN {i}" for i, r in enumerate(schema.REASONS))
    return (
        f"(CASE WHEN reason IS NULL THEN NULL WHEN raw IS NOT NULL THEN {NEEDS_RAW} "
        f"ELSE (CASE reason {cases} ELSE {NEEDS_RAW} END) END)::TINYINT"
    )


def sorted_rows(
    con: duckdb.DuckDBPyConnection,
    grid: Grid,
    batch_rows: int,
    *,
    one_file: bool = False,
    null_columns: tuple[str, ...] = (),
    rejects: bool = False,
) -> Iterator[pa.RecordBatch]:
    """Yield the rows that passed the SQL checks, sorted by vehicle and time, in the columns of
    :data:`CANDIDATE_COLUMNS`.

    Only these rows are sorted, and without the columns that only rejects need. Columns that
    hold one value on every row are not sorted or fetched either, but added to each batch:
    ``fid`` (0) when the input is ``one_file``, and ``null_columns`` (NULL on every row:
    :attr:`readers.Source.null_columns`).

    ``rejects``: every row of ``src``, with its :data:`CODE` column last, the rows that passed
    (code NULL) first: one scan of the input for both (:class:`RejectTail` takes the rest).
    """
    constant = {"fid"} if one_file else set()
    constant |= set(null_columns) & {"occupied", "trip_key"}
    fetched = [c for c in CANDIDATE_COLUMNS if c not in constant]
    order = "vehicle, t, line" if one_file else "vehicle, t, fid, line"
    if rejects:
        columns = ", ".join(CANDIDATE_COLUMNS)
        query = f"SELECT {columns}, {reason_code()} AS {CODE} FROM ({checked(grid)})"
        fetched.append(CODE)
        order = f"{CODE} IS NOT NULL, {order}"
    else:
        query = candidates(grid)
    if not constant:
        yield from con.sql(f"{query} ORDER BY {order}").to_arrow_reader(batch_rows)
        return
    schema = con.sql(f"{query} LIMIT 0").to_arrow_table().schema
    rel = con.sql(f"SELECT {', '.join(fetched)} FROM ({query}) ORDER BY {order}")
    for rb in rel.to_arrow_reader(batch_rows):
        n = len(rb)
        arrays = [
            rb.column(c)
            if c not in constant
            else pa.nulls(n, schema.field(c).type)
            if c != "fid"
            else pa.repeat(pa.scalar(0, schema.field(c).type), n)
            for c in schema.names
        ]
        yield pa.RecordBatch.from_arrays(arrays, schema=schema)


class RejectTail:
    """The SQL rejects at the end of :func:`sorted_rows` with ``rejects``: :meth:`split` passes
    the candidates on and writes the rejected rows to a Parquet part at ``path`` (their number
    in ``rows``); :meth:`copy` then writes them as :func:`copy_sql_rejects` does, which spares
    the input's second scan (a fifth of the time DuckDB spends on a Parquet input)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows = 0
        self.rescan = False
        self._writer: pq.ParquetWriter | None = None

    def split(self, batches: Iterable[pa.RecordBatch]) -> Iterator[pa.RecordBatch]:
        """Yield the candidate rows of ``batches`` (without the code column); keep the rest."""
        for rb in batches:
            code = rb.column(CODE)
            n_rejected = len(rb) - code.null_count
            if n_rejected < len(rb):  # the rejects come last: the candidates are a head
                yield rb.slice(0, len(rb) - n_rejected).drop_columns([CODE])
            if n_rejected:
                self._keep(rb.slice(len(rb) - n_rejected))

    def _keep(self, rb: pa.RecordBatch) -> None:
        self.rows += len(rb)
        codes = rb.column(CODE).to_numpy(zero_copy_only=False)
        vehicle = rb.schema.field("vehicle").type
        plain = pa.types.is_integer(vehicle) or pa.types.is_string(vehicle)
        # A vehicle of another type might not come back from Parquet as the same text.
        self.rescan = self.rescan or not plain or bool((codes == NEEDS_RAW).any())
        if self._writer is None:
            self._writer = pq.ParquetWriter(self.path, rb.schema, compression="zstd")
        self._writer.write_batch(rb)

    def copy(self, con: duckdb.DuckDBPyConnection, grid: Grid, files: list[str], path: Path) -> int:
        """Write the kept rejects to ``path`` as :func:`copy_sql_rejects` writes them (by that
        function itself, a second scan of the input, when a row needs its raw text, the
        vehicle is neither an integer nor text, or there are none) and return how many rows
        were written."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        try:
            # No tail at all: the scan writes the empty part in the input's column types (and
            # NOT NULLs), which the merged rejects keep.
            if self.rescan or not self.rows:
                return copy_sql_rejects(con, grid, files, path)
            rows = f"SELECT * FROM read_parquet({literal(self.path)})"
            _register_files(con, files)
            con.register(
                "reasons",
                pa.table(
                    {
                        CODE: pa.array(range(len(schema.REASONS)), pa.int8()),
                        "reason": pa.array(schema.REASONS, pa.string()),
                    }
                ),
            )
            con.sql(f"""
                COPY (
                    SELECT f.source, c.line::BIGINT AS line,
                           CAST(c.vehicle AS VARCHAR) AS vehicle_id,
                           CASE WHEN c.t BETWEEN -1e11 AND 1e11 THEN to_timestamp(c.t) END AS ts,
                           c.lon, c.lat, NULL::VARCHAR AS raw, r.reason
                    FROM ({rows}) c LEFT JOIN files f USING (fid) JOIN reasons r USING ({CODE})
                    ORDER BY c.fid, c.line, c.t  -- in file order, the same on every run
                ) TO {literal(path)} (FORMAT parquet, COMPRESSION zstd)
            """)
            return self.rows
        finally:
            self.path.unlink(missing_ok=True)


def candidates(grid: Grid) -> str:
    """SQL over ``src``: the rows that passed the SQL checks, in the columns cleaning reads."""
    return f"""
        SELECT fid, line, vehicle, t, lon, lat, occupied, trip_key FROM ({checked(grid)})
        WHERE reason IS NULL
    """


def count_rows(con: duckdb.DuckDBPyConnection, relation: str) -> int:
    """Return the number of rows of ``relation`` (a table, a view or ``read_parquet(...)``)."""
    return int(scalar(con, f"SELECT count(*) FROM {relation}"))


def copy_sql_rejects(
    con: duckdb.DuckDBPyConnection, grid: Grid, files: list[str], path: Path
) -> int:
    """Write the rows rejected by SQL checks straight from DuckDB (never through Python), in
    file order.

    Returns how many rows were written.
    """
    _register_files(con, files)
    con.sql(f"""
        COPY (
            SELECT f.source, c.line::BIGINT AS line, CAST(c.vehicle AS VARCHAR) AS vehicle_id,
                   CASE WHEN c.t BETWEEN -1e11 AND 1e11 THEN to_timestamp(c.t) END AS ts,
                   c.lon, c.lat, c.raw, c.reason
            FROM ({checked(grid)}) c LEFT JOIN files f USING (fid)
            WHERE c.reason IS NOT NULL
            ORDER BY c.fid, c.line, c.t  -- in file order, the same on every run
        ) TO {literal(path)} (FORMAT parquet, COMPRESSION zstd)
    """)
    return count_rows(con, f"read_parquet({literal(path)})")


def _register_files(con: duckdb.DuckDBPyConnection, files: list[str]) -> None:
    """Register table ``files``: each file id (``fid``) with its name (``source``)."""
    con.register(
        "files",
        pa.table(
            {"fid": pa.array(range(len(files)), pa.int32()), "source": pa.array(files, pa.string())}
        ),
    )


def merge_rejects(
    con: duckdb.DuckDBPyConnection, parts: list[Path], out: Path, *, fingerprint: str = ""
) -> dict[str, int]:
    """Concatenate the reject parts into ``out`` (atomically, recording ``fingerprint``) and
    return counts by reason."""
    union = " UNION ALL ".join(
        f"SELECT source, line, vehicle_id, ts::TIMESTAMPTZ AS ts, lon, lat, raw, reason "
        f"FROM read_parquet({literal(p)})"
        for p in parts
    )
    with atomic_path(out) as tmp:
        con.sql(f"COPY ({union}) TO {literal(tmp)} ({parquet_options(fingerprint)})")
    for p in parts:
        p.unlink()
    rows = con.sql(f"SELECT reason, count(*) FROM read_parquet({literal(out)}) GROUP BY 1")
    return {str(r): int(n) for r, n in rows.fetchall()}


def data_bbox(con: duckdb.DuckDBPyConnection) -> tuple[float, float, float, float] | None:
    """Return the 0.1-99.9% extent (min lon, min lat, max lon, max lat) of the parsed fixes.

    Robust to the far-away garbage fixes of real data; None when no fix is usable.
    """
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
        return None
    return (float(row[0]), float(row[1]), float(row[2]), float(row[3]))


def parquet_options(fingerprint: str) -> str:
    """Return the options of a DuckDB ``COPY ... TO`` Parquet that records ``fingerprint``."""
    meta = f", KV_METADATA {{{FINGERPRINT_KEY}: {literal(fingerprint)}}}" if fingerprint else ""
    return f"FORMAT parquet, COMPRESSION zstd{meta}"
