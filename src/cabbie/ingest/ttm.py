"""Moves -> traverse-time maps: DuckDB aggregation of moves.parquet into ``TrafficMaps``."""

from __future__ import annotations

from pathlib import Path

import duckdb
import numpy as np
import numpy.typing as npt

from cabbie.db import literal
from cabbie.grid import Grid
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.schema import InputError
from cabbie.maps import EPOCH_DAY, TrafficMaps

#: The most calendar days the maps' day axis may span, first to last day with data. The axis
#: lists every day in between (so "the same slot on the previous day" is an index step), and
#: a span of decades would ask for gigabytes; data spanning more is an error.
MAX_DAY_SPAN = 366


def calendar_days(first: int, last: int, cfg: IngestConfig) -> npt.NDArray[np.datetime64]:
    """Return the local dates between day numbers ``first`` and ``last`` (days since 1970-01-01)
    that the maps hold: every day, or with ``cfg.weekdays_only`` the weekdays not in holidays."""
    days = np.arange(first, last + 1)
    if cfg.weekdays_only:
        days = days[((days + 3) % 7 < 5) & ~np.isin(days, cfg.holiday_days)]
    return EPOCH_DAY + days.astype("timedelta64[D]")


def build_ttm(
    con: duckdb.DuckDBPyConnection,
    moves_path: Path,
    grid: Grid,
    cfg: IngestConfig,
    *,
    where: str = "true",
) -> TrafficMaps:
    """Aggregate moves.parquet into the TTM tensor with DuckDB (robust statistic if asked).

    ``where``: an SQL condition on the moves' columns, to build maps from a subset of trips.
    """
    relation = f"read_parquet({literal(moves_path)})"
    return maps_from_rows(con.sql(aggregate_sql(relation, cfg, where)).fetchnumpy(), grid, cfg)


def maps_from_rows(rows: dict[str, np.ndarray], grid: Grid, cfg: IngestConfig) -> TrafficMaps:
    """Return the maps holding the rows of :func:`aggregate_sql` (columns in its order)."""
    day_no = rows["day_no"].astype(np.int64)
    first, last = (int(day_no.min()), int(day_no.max())) if len(day_no) else (0, -1)
    if last - first + 1 > MAX_DAY_SPAN:
        a, b = (str(EPOCH_DAY + np.timedelta64(d, "D")) for d in (first, last))
        raise InputError(
            f"the moves span {last - first + 1:,} days, {a} to {b}; the maps hold at most "
            f"{MAX_DAY_SPAN} days from the first to the last day with data: filter the input "
            "to one period (stray fixes far from the rest often have a wrong clock)"
        )
    days = calendar_days(first, last, cfg)
    day_index = np.full(max(last - first + 1, 0), -1, dtype=np.int64)
    day_index[(days - EPOCH_DAY).astype(np.int64) - first] = np.arange(len(days))
    shape = (len(days), cfg.n_slots, 8, grid.rows, grid.cols)
    ttm = np.full(shape, np.nan, dtype=np.float32)
    count = np.zeros(shape, dtype=np.int32)
    if len(day_no):
        di = day_index[day_no - first]
        idx = (
            di,
            rows["slot"].astype(np.int64),
            rows["direction"].astype(np.int64),
            rows["row"].astype(np.int64),
            rows["col"].astype(np.int64),
        )
        values = list(rows.values())
        ttm[idx] = values[5]
        count[idx] = values[6]
    slot_start = (cfg.first_slot_s + np.arange(cfg.n_slots) * cfg.slot_s).astype(np.int64)
    return TrafficMaps(ttm, count, days, slot_start, grid, cfg.slot_s, cfg.tz, cfg.ttm_stat)


def aggregate_sql(relation: str, cfg: IngestConfig, where: str = "true") -> str:
    """SQL: (day_no, slot, direction, row, col, statistic, count) of the moves with a time.

    ``relation``: the moves (``read_parquet(...)``, a table or a view), with at least their
    day, slot, direction, row, col and traverse_s, and the columns ``where`` names. Every move
    of a (day, slot, direction, row, col) must be in it: the Spark engine runs this on each
    partition of the moves hashed by those keys (:mod:`cabbie.ingest.spark`).
    """
    src = (
        f"(SELECT *, (day - DATE '1970-01-01') AS day_no FROM {relation} "
        f"WHERE traverse_s IS NOT NULL AND NOT isnan(traverse_s) AND ({where}))"
    )
    keys = "day_no, slot, direction, row, col"
    if cfg.ttm_stat == "mean":
        return f"SELECT {keys}, avg(traverse_s), count(*) FROM {src} GROUP BY ALL"
    if cfg.ttm_stat == "median":
        return f"SELECT {keys}, median(traverse_s), count(*) FROM {src} GROUP BY ALL"
    lo, hi = cfg.trim, 1 - cfg.trim  # trimmed mean: drop cfg.trim of each tail, count every move
    return f"""
        WITH s AS (SELECT * FROM {src}),
        q AS (SELECT {keys}, quantile_cont(traverse_s, {lo}) AS lo,
                     quantile_cont(traverse_s, {hi}) AS hi, count(*) AS n FROM s GROUP BY ALL)
        SELECT q.day_no, q.slot, q.direction, q.row, q.col,
               avg(s.traverse_s) FILTER (WHERE s.traverse_s BETWEEN q.lo AND q.hi),
               any_value(q.n)
        FROM s JOIN q USING ({keys}) GROUP BY ALL
    """
