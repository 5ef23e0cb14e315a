"""DuckDB helpers: a configured connection, single values, SQL string literals."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import duckdb


def connect(scratch: Path | None = None, *, memory_limit: str = "4GB") -> duckdb.DuckDBPyConnection:
    """Return a DuckDB connection in UTC that spills to ``scratch`` beyond ``memory_limit``."""
    con = duckdb.connect()
    con.sql(f"SET memory_limit = '{memory_limit}'")
    if scratch is not None:
        scratch.mkdir(parents=True, exist_ok=True)
        con.sql(f"SET temp_directory = {literal(scratch)}")
    con.sql("SET enable_progress_bar = false")
    con.sql("SET TimeZone = 'UTC'")
    con.sql("SET preserve_insertion_order = true")
    return con


def scalar(con: duckdb.DuckDBPyConnection, sql: str) -> Any:
    """Return the first value of the first row of ``sql`` (None when there is no row)."""
    rows = con.sql(sql).fetchall()
    return rows[0][0] if rows else None


def first_row(con: duckdb.DuckDBPyConnection, sql: str) -> tuple[Any, ...] | None:
    """Return the first row of ``sql`` or None."""
    rows = con.sql(sql).fetchall()
    return tuple(rows[0]) if rows else None


def literal(value: str | Path) -> str:
    """Return ``value`` as a quoted SQL string literal."""
    return "'" + str(value).replace("'", "''") + "'"
