"""The ingest's SQL over the view ``src``: row checks that need no ordering, the sorted stream,
the rejects written straight from DuckDB, and the data's own bounding box.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import duckdb
import pyarrow as pa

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


def sorted_rows(
    con: duckdb.DuckDBPyConnection,
    grid: Grid,
    batch_rows: int,
    *,
    one_file: bool = False,
    null_columns: tuple[str, ...] = (),
) -> Iterator[pa.RecordBatch]:
    """Yield the rows that passed the SQL checks, sorted by vehicle and time, in the columns of
    :data:`CANDIDATE_COLUMNS`.

    Only these rows are sorted, and without the columns that only rejects need. Columns that
    hold one value on every row are not sorted or fetched either, but added to each batch:
    ``fid`` (0) when the input is ``one_file``, and ``null_columns`` (NULL on every row:
    :attr:`readers.Source.null_columns`); each costs the sort a payload column and the fetch
    a conversion (a fifth of the sort and fetch for the usual two).
    """
    query = candidates(grid)
    constant = {"fid"} if one_file else set()
    constant |= set(null_columns) & {"occupied", "trip_key"}
    if not constant:
        yield from con.sql(f"{query} ORDER BY vehicle, t, fid, line").to_arrow_reader(batch_rows)
        return
    schema = con.sql(f"{query} LIMIT 0").to_arrow_table().schema
    fetched = [c for c in CANDIDATE_COLUMNS if c not in constant]
    order = "vehicle, t, line" if one_file else "vehicle, t, fid, line"
    rel = con.sql(f"SELECT {', '.join(fetched)} FROM ({query}) ORDER BY {order}")
    for rb in rel.to_arrow_reader(batch_rows):
        n = len(rb)
        arrays = [
            rb.column(c)
            if c not in constant
            else pa.nulls(n, schema.field(c).type)
            if c != "fid"
            else pa.repeat(pa.scalar(0, schema.field(c).type), n)
            for c in CANDIDATE_COLUMNS
        ]
        yield pa.RecordBatch.from_arrays(arrays, schema=schema)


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
            FROM ({checked(grid)}) c LEFT JOIN files f USING (fid)
            WHERE c.reason IS NOT NULL
            ORDER BY c.fid, c.line, c.t  -- in file order, the same on every run
        ) TO {literal(path)} (FORMAT parquet, COMPRESSION zstd)
    """)
    return count_rows(con, f"read_parquet({literal(path)})")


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
