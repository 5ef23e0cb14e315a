"""Moves + trips -> driving demonstrations (state, destination, action, day, slot)."""

from __future__ import annotations

from pathlib import Path

import duckdb

from cabbie.db import literal, scalar
from cabbie.ingest.sql import parquet_options
from cabbie.run import atomic_path


def write_demos(
    con: duckdb.DuckDBPyConnection,
    moves: Path,
    trips: Path,
    out: Path,
    *,
    fingerprint: str = "",
    trip_range: tuple[int, int] | None = None,
) -> int:
    """Write demos.parquet (one row per driving decision, recording ``fingerprint``) and return
    its row count.

    Columns: trip_id, step, day, slot, row, col, dest_row, dest_col, action. The destination is
    the trip's last cell; the action is the direction the driver left the cell in.
    ``trip_range`` (first, end): only the trips with ids in [first, end) (a part of the demos,
    for the Spark engine's tasks).
    """
    where = (
        "true"
        if trip_range is None
        else f"trip_id >= {trip_range[0]} AND trip_id < {trip_range[1]}"
    )
    with atomic_path(out) as tmp:
        con.sql(f"""
            COPY (
                SELECT m.trip_id, m.step, m.day, m.slot, m.row, m.col,
                       t.dest_row, t.dest_col, m.direction AS action
                FROM (SELECT * FROM read_parquet({literal(moves)}) WHERE {where}) m
                    JOIN (SELECT * FROM read_parquet({literal(trips)}) WHERE {where}) t
                    USING (trip_id)
                ORDER BY m.trip_id, m.step
            ) TO {literal(tmp)} ({parquet_options(fingerprint)})
        """)
    return int(scalar(con, f"SELECT count(*) FROM read_parquet({literal(out)})"))
