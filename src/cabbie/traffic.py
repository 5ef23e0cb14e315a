"""Moves -> traverse-time maps (TTM), and the reward-map transform of the paper (eq. 12).

``ttm[day, slot, dir, row, col]`` is the mean (or median / trimmed mean) traverse time in seconds
of the moves that leave cell (row, col) in direction ``dir`` and entered it during that slot;
``count`` holds the number of moves behind each entry; no data is NaN, never 0.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import duckdb
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.artifacts import RunError, write_npz
from cabbie.config import IngestConfig
from cabbie.grid import Grid

_EPOCH_DAY = np.datetime64("1970-01-01", "D")
#: Local hours counted as peak in reports and metrics (the paper's morning and evening rush).
PEAK_HOURS = ((8.0, 10.0), (17.0, 19.0))


def peak_mask(slot_start: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """Return which slots (seconds after local midnight) start inside the peak hours."""
    h = np.asarray(slot_start) / 3600
    return np.any([(h >= a) & (h < b) for a, b in PEAK_HOURS], axis=0)


@dataclass
class TrafficMaps:
    """The TTM tensor of a run with its axes."""

    ttm: npt.NDArray[np.float32]  # [day, slot, dir, row, col] seconds, NaN = no data
    count: npt.NDArray[np.int32]  # [day, slot, dir, row, col] moves behind each entry
    day: npt.NDArray[np.datetime64]  # [day] local calendar dates
    slot_start: npt.NDArray[np.int64]  # [slot] seconds after local midnight
    grid: Grid
    slot_s: int
    tz: str
    stat: str

    def save(self, path: Path) -> None:
        """Write the maps to ``path`` (.npz, atomically)."""
        write_npz(
            path,
            ttm=self.ttm,
            count=self.count,
            day=self.day,
            slot_start=self.slot_start,
            grid=np.array(json.dumps(self.grid.to_dict())),
            slot_s=np.array(self.slot_s),
            tz=np.array(self.tz),
            stat=np.array(self.stat),
        )

    @classmethod
    def load(cls, path: Path) -> TrafficMaps:
        """Read maps written by :meth:`save`."""
        if not Path(path).exists():
            raise RunError(f"{path}: no traverse-time maps; run `cabbie ingest` first")
        with np.load(path, allow_pickle=False) as z:
            return cls(
                ttm=z["ttm"],
                count=z["count"],
                day=z["day"],
                slot_start=z["slot_start"],
                grid=Grid.from_dict(json.loads(str(z["grid"]))),
                slot_s=int(z["slot_s"]),
                tz=str(z["tz"]),
                stat=str(z["stat"]),
            )

    def day_positions(self, dates: pa.Array | pa.ChunkedArray) -> npt.NDArray[np.int64]:
        """Return each date's index on the ``day`` axis (-1 for dates the maps do not have)."""
        d = pc.cast(dates, pa.int32()).to_numpy(zero_copy_only=False).astype(np.int64)
        axis = (self.day - _EPOCH_DAY).astype(np.int64)
        if not len(axis):
            return np.full(len(d), -1, dtype=np.int64)
        pos = np.clip(np.searchsorted(axis, d), 0, len(axis) - 1)
        return np.where(axis[pos] == d, pos, -1)

    def on_days(self, days: npt.NDArray[np.datetime64]) -> npt.NDArray[np.float32]:
        """Return the TTM on another day axis ``days`` (NaN for the days these maps lack)."""
        out = np.full((len(days), *self.ttm.shape[1:]), np.nan, dtype=np.float32)
        index = {d: i for i, d in enumerate(self.day.tolist())}
        for j, d in enumerate(days.tolist()):
            if d in index:
                out[j] = self.ttm[index[d]]
        return out

    def coverage_by_slot(self) -> npt.NDArray[np.float64]:
        """Return, per slot of day, the share of on-map (day, dir, cell) entries with data."""
        valid = self.grid.valid_moves()  # [dir, row, col]
        has = (self.count > 0) & valid[None, None]
        denom = valid.sum() * self.count.shape[0]
        return has.sum(axis=(0, 2, 3, 4)) / max(int(denom), 1)


def direction_medians(ttm: npt.NDArray[np.floating]) -> npt.NDArray[np.float64]:
    """Return the median finite traverse time per direction of ``ttm[..., 8, R, C]`` (NaN: none)."""
    finite = np.where(np.isfinite(ttm), ttm, np.nan).astype(np.float64)
    flat = np.moveaxis(finite, -3, 0).reshape(finite.shape[-3], -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a direction with no data stays NaN
        return np.asarray(np.nanmedian(flat, axis=1))


def calendar_days(first: int, last: int, *, weekdays_only: bool) -> npt.NDArray[np.datetime64]:
    """Return the local dates between day numbers ``first`` and ``last`` (days since 1970-01-01)."""
    days = np.arange(first, last + 1)
    if weekdays_only:
        days = days[(days + 3) % 7 < 5]
    return _EPOCH_DAY + days.astype("timedelta64[D]")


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
    m = str(moves_path).replace("'", "''")
    src = (
        f"(SELECT *, (day - DATE '1970-01-01') AS day_no FROM read_parquet('{m}') "
        f"WHERE traverse_s IS NOT NULL AND NOT isnan(traverse_s) AND ({where}))"
    )
    keys = "day_no, slot, direction, row, col"
    if cfg.ttm_stat == "mean":
        sql = f"SELECT {keys}, avg(traverse_s), count(*) FROM {src} GROUP BY ALL"
    elif cfg.ttm_stat == "median":
        sql = f"SELECT {keys}, median(traverse_s), count(*) FROM {src} GROUP BY ALL"
    else:  # trimmed mean: drop cfg.trim of each tail, count every move
        lo, hi = cfg.trim, 1 - cfg.trim
        sql = f"""
            WITH s AS (SELECT * FROM {src}),
            q AS (SELECT {keys}, quantile_cont(traverse_s, {lo}) AS lo,
                         quantile_cont(traverse_s, {hi}) AS hi, count(*) AS n FROM s GROUP BY ALL)
            SELECT q.day_no, q.slot, q.direction, q.row, q.col,
                   avg(s.traverse_s) FILTER (WHERE s.traverse_s BETWEEN q.lo AND q.hi),
                   any_value(q.n)
            FROM s JOIN q USING ({keys}) GROUP BY ALL
        """
    rows = con.sql(sql).fetchnumpy()
    day_no = rows["day_no"].astype(np.int64)
    first, last = (int(day_no.min()), int(day_no.max())) if len(day_no) else (0, -1)
    days = calendar_days(first, last, weekdays_only=cfg.weekdays_only)
    day_index = np.full(max(last - first + 1, 0), -1, dtype=np.int64)
    day_index[(days - _EPOCH_DAY).astype(np.int64) - first] = np.arange(len(days))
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
    slot_start = (cfg.hours[0] * 3600 + np.arange(cfg.n_slots) * cfg.slot_s).astype(np.int64)
    return TrafficMaps(ttm, count, days, slot_start, grid, cfg.slot_s, cfg.tz, cfg.ttm_stat)


@dataclass
class RewardTransform:
    """Eq. (12) of the paper: traverse times min-max scaled into rewards in [-1, 0].

    As printed, eq. (12) reads ``(TTM - max) / (max - min)``, which gives the fastest move -1 and
    the slowest 0; we use ``-(TTM - min) / (max - min)`` so that a slower move is a lower reward
    (fastest 0, slowest -1), which is what value iteration on a reward needs. ``max`` and ``min``
    are fitted on the training days only. ``upper_quantile`` < 1 uses that
    quantile as ``max`` (times above it map to -1), so a few GPS outliers cannot squash every
    other reward towards 0. Blank entries and moves off the map get ``blank`` (a large negative).
    """

    blank: float = -5.0
    upper_quantile: float = 1.0
    max_: float | None = None
    min_: float | None = None

    def fit(self, ttm: npt.NDArray[np.floating], train_days: npt.ArrayLike) -> RewardTransform:
        """Fit max and min on ``ttm[train_days]``; return self."""
        obs = np.asarray(ttm)[np.asarray(train_days)]
        obs = obs[np.isfinite(obs)]
        if obs.size == 0:
            raise ValueError("no observed traverse times on the training days")
        self.min_ = float(obs.min())
        self.max_ = float(np.quantile(obs, self.upper_quantile))
        return self

    def transform(self, ttm: npt.NDArray[np.floating], grid: Grid) -> npt.NDArray[np.float32]:
        """Return rewards of the same shape as ``ttm`` ([..., 8, rows, cols])."""
        if self.max_ is None or self.min_ is None:
            raise ValueError("RewardTransform.transform called before fit")
        span = max(self.max_ - self.min_, 1e-9)
        r = -(np.minimum(np.asarray(ttm, dtype=np.float64), self.max_) - self.min_) / span
        r = np.where(np.isfinite(r), r, self.blank)
        r = np.where(grid.valid_moves(), r, self.blank)
        return r.astype(np.float32)
