"""One batch of whole vehicles, sorted by (vehicle, time): clean, split into trips, match to
the grid (:mod:`clean`, :mod:`trips`, :mod:`matching`), as the Arrow tables of :mod:`tables`.

Also the stream that cuts DuckDB's sorted rows into such batches, and the row accounting
across batches.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.grid import Grid, local_metres
from cabbie.ingest import schema
from cabbie.ingest.byvehicle import Part
from cabbie.ingest.clean import (
    duplicate_masks,
    fast_after_removal,
    fast_segments,
    speed_spikes,
    window_masks,
)
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.matching import Visits, cell_visits, moves_from_visits, visits_per_trip
from cabbie.ingest.readers import Source
from cabbie.ingest.tables import (
    moves_table,
    points_table,
    rejects_table,
    trips_table,
    vehicle_names,
)
from cabbie.ingest.trips import segment_trips
from cabbie.timezone import local_to_utc, utc_offsets

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

_REASON_CODE = {r: i for i, r in enumerate(schema.REASONS)}


#: A carried vehicle is joined to the rows after it when these are fewer (copying them is
#: cheap), else it is a batch of its own and the rows after it are used in place.
JOIN_ROWS = 65_536


def whole_vehicles(reader: Iterable[pa.RecordBatch]) -> Iterator[pa.Table]:
    """Re-cut a stream sorted by vehicle into tables that each hold whole vehicles.

    Each batch's rows up to its last vehicle are used in place (one chunk, no copy); that
    vehicle, which may go on in the next batch, is carried and becomes a table of its own, or
    the head of the next batch's where that one is small (:data:`JOIN_ROWS`).
    """
    carry: list[pa.RecordBatch] = []  # the pieces of the last vehicle seen so far
    for rb in reader:
        if not len(rb):
            continue
        veh = rb.column("vehicle")
        if carry:
            last = carry[-1].column("vehicle")[len(carry[-1]) - 1]
            other = pc.not_equal(veh, last).to_numpy(zero_copy_only=False)
            if not other.any():  # the carried vehicle goes on past this batch
                carry.append(rb)
                continue
            head = int(np.argmax(other))  # the rows that end the carried vehicle
            carry.append(rb.slice(0, head))
            rb, veh = rb.slice(head), veh.slice(head)
            if len(rb) >= JOIN_ROWS:
                yield _joined(carry)
                carry = []
        same = pc.equal(veh, veh[len(veh) - 1]).to_numpy(zero_copy_only=False)
        cut = int(np.argmax(same))  # the last vehicle may go on in the next batch
        if cut:
            part = rb.slice(0, cut)
            yield _joined([*carry, part]) if carry else pa.Table.from_batches([part])
            carry = []
        carry.append(rb.slice(cut))
    if carry:
        yield _joined(carry)


def _joined(pieces: list[pa.RecordBatch]) -> pa.Table:
    """Return the pieces as one table of one chunk per column."""
    return pa.Table.from_batches(pieces).combine_chunks()


@dataclass
class BatchResult:
    """Output of :func:`process_vehicles` for one batch of whole vehicles."""

    points: pa.Table
    rejects: pa.Table
    trips: pa.Table
    moves: pa.Table
    n_trips: int
    stats: Counter[str]

    def from_trip(self, first_trip: int) -> BatchResult:
        """Return this result with its trip ids (numbered from 0 in the batch) from
        ``first_trip``: batches are processed side by side, each numbering its own trips, and
        take their place in the run's numbering in stream order."""
        if not first_trip:
            return self
        return replace(
            self,
            points=shift_trips(self.points, first_trip),
            trips=shift_trips(self.trips, first_trip),
            moves=shift_trips(self.moves, first_trip),
        )

    def tables(self) -> dict[str, pa.Table]:
        """Return the tables by artifact: points, rejects, trips, moves."""
        return {
            "points": self.points,
            "rejects": self.rejects,
            "trips": self.trips,
            "moves": self.moves,
        }


def shift_trips(table: pa.Table, first_trip: int) -> pa.Table:
    """Return ``table`` with its trip ids (numbered from 0 in their part) from ``first_trip``
    (NULL, a fix in no trip, stays NULL)."""
    i = table.schema.get_field_index("trip_id")
    if not first_trip or i < 0:
        return table
    col = table.column(i)
    shifted = pc.add(col, pa.scalar(first_trip, col.type))
    return table.set_column(i, table.schema.field(i), shifted)


@dataclass
class Fixes:
    """One batch's rows as arrays, in stream order."""

    vid: IntArray  # vehicle number, non-decreasing from 0
    t: FloatArray  # UTC epoch seconds
    local: FloatArray  # local wall-clock epoch seconds (the run's time zone)
    lon: FloatArray
    lat: FloatArray
    x: FloatArray  # metres east and north (equirectangular, grid.local_metres)
    y: FloatArray


@dataclass
class Matched:
    """A batch's trips on the grid: raw trip numbers (from segmentation) and kept trip ids."""

    visits: Visits  # cell visits, numbered by raw trip number (``fix``: the kept row)
    n_cells: IntArray  # visits per raw trip number
    good: BoolArray  # raw trip number kept (at least min_cells visits)
    new_id: IntArray  # trip id of each raw trip number (-1: dropped)
    trip_id: IntArray  # trip id of each kept fix (-1: in no kept trip)


@dataclass
class Cleaned:
    """One batch of whole vehicles cleaned, split into trips and matched, before its tables."""

    fixes: Fixes
    code: npt.NDArray[np.int8]  # per row: reject code (an index into schema.REASONS), -1 kept
    keep: IntArray  # the kept rows
    fast: BoolArray  # per kept row but the first: reached too fast from the kept row before
    occupied: BoolArray | None  # per kept row
    #: Per kept row its segment, the trip number before trips of fewer than ``min_cells`` cells
    #: are dropped (-1: in no trip): the live state needs a trip still too short to keep.
    segment: IntArray
    matched: Matched


def clean_split_match(
    cand: pa.Table, src: Source, grid: Grid, cfg: IngestConfig, first_trip: int
) -> Cleaned:
    """Clean, segment and match one batch of whole vehicles sorted by (vehicle, time): the
    arrays of :func:`process_vehicles` (the live state reads them without the tables)."""
    f = batch_fixes(cand, src, grid, cfg)
    code, keep, fast = reject_codes(f, cfg)
    occupied, trip_key = source_trips(cand, keep)
    kt = f.t[keep]
    trip_no = segment_trips(
        f.vid[keep], kt, f.x[keep], f.y[keep], cfg, occupied=occupied, trip_key=trip_key, fast=fast
    )
    m = match_trips(trip_no, kt, f.lon[keep], f.lat[keep], grid, cfg.min_cells, first_trip)
    return Cleaned(f, code, keep, fast, occupied, trip_no, m)


def process_vehicles(
    cand: pa.Table,
    src: Source,
    grid: Grid,
    cfg: IngestConfig,
    files: pa.Array,
    first_trip: int,
) -> BatchResult:
    """Clean, segment and match one batch of whole vehicles sorted by (vehicle, time).

    ``cand`` holds the rows that passed the row-level checks in SQL (one chunk per column).
    Returns the kept points, the rows rejected here, the kept trips (ids from ``first_trip``)
    and their moves.
    """
    c = clean_split_match(cand, src, grid, cfg, first_trip)
    f, code, keep, occupied, m = c.fixes, c.code, c.keep, c.occupied, c.matched
    kt = f.t[keep]
    names = vehicle_names(cand.column("vehicle"), f.vid)
    kveh = pa.DictionaryArray.from_arrays(pa.array(f.vid[keep], pa.int32()), names)
    stats: Counter[str] = Counter(trips_too_short=int((~m.good).sum()))
    stats["fixes_in_trips"] = int((m.trip_id >= 0).sum())
    return BatchResult(
        points=points_table(kveh, kt, f.lon[keep], f.lat[keep], occupied, m.trip_id),
        rejects=rejects_table(cand, files, names, f.vid, f.t, f.lon, f.lat, code),
        trips=trips_table(
            m.trip_id, kt, kveh, cand.column("trip_key"), keep, m.visits, m.good, m.n_cells, cfg
        ),
        moves=moves_table(moves_from_visits(m.visits), m.good, m.new_id, cfg),
        n_trips=int(m.good.sum()),
        stats=stats,
    )


def batch_fixes(cand: pa.Table, src: Source, grid: Grid, cfg: IngestConfig) -> Fixes:
    """Return the batch's columns as arrays, with vehicle numbers, UTC and local times, metres."""
    vid = vehicle_numbers(cand.column("vehicle"))
    t = cand.column("t").to_numpy(zero_copy_only=False).astype(np.float64)
    if src.time_is_local:
        local = t
        t = local_to_utc(local, cfg.tz)
    else:
        local = t + utc_offsets(t, cfg.tz)
    lon = cand.column("lon").to_numpy(zero_copy_only=False)
    lat = cand.column("lat").to_numpy(zero_copy_only=False)
    x, y = local_metres(lon, lat, lat0=(grid.min_lat + grid.max_lat) / 2)
    return Fixes(vid, t, local, lon, lat, x, y)


def vehicle_numbers(veh: pa.ChunkedArray) -> IntArray:
    """Return 0, 1, ... per row of a column sorted by vehicle: the vehicle's number in the batch.

    A dictionary column (:mod:`byvehicle`'s, whose dictionary has no repeats) is compared by
    its indices, text by value.
    """
    n = len(veh)
    vid = np.zeros(n, dtype=np.int64)
    if n > 1:
        if pa.types.is_dictionary(veh.type):
            idx = veh.combine_chunks().indices.to_numpy()
            change = idx[1:] != idx[:-1]
        else:
            change = pc.not_equal(veh.slice(1), veh.slice(0, n - 1)).to_numpy(zero_copy_only=False)
        vid[1:] = np.cumsum(change)
    return vid


def reject_codes(f: Fixes, cfg: IngestConfig) -> tuple[npt.NDArray[np.int8], IntArray, BoolArray]:
    """Apply the cleaning steps in the order of ``schema.REASONS``.

    Returns each row's reject code (an index into ``schema.REASONS``, -1 when kept), the kept
    rows, and which of the kept rows are reached too fast from the previous kept row.
    """
    code = window_codes(f.local, cfg)
    alive = np.flatnonzero(code < 0)
    av, at = f.vid[alive], f.t[alive]
    dup, conflict = duplicate_masks(av, at, f.lon, f.lat, rows=alive)
    if dup.any() or conflict.any():
        code[alive[dup]] = _REASON_CODE[schema.DUPLICATE]
        code[alive[conflict]] = _REASON_CODE[schema.TIME_CONFLICT]
        unique = ~(dup | conflict)
        alive, av, at = alive[unique], av[unique], at[unique]
    ax, ay = f.x[alive], f.y[alive]
    fast = fast_segments(av, at, ax, ay, cfg.max_speed_kmh)
    spikes = speed_spikes(av, at, ax, ay, cfg.max_speed_kmh, fast=fast)
    code[alive[spikes]] = _REASON_CODE[schema.SPEED_JUMP]
    kept_alive = np.flatnonzero(~spikes)  # positions within ``alive``
    fast = fast_after_removal(fast, kept_alive, av, at, ax, ay, cfg.max_speed_kmh)
    return code, alive[kept_alive], fast


def window_codes(local: FloatArray, cfg: IngestConfig) -> npt.NDArray[np.int8]:
    """Return each row's time-window reject code (-1: inside) from local epoch seconds."""
    code = np.full(len(local), -1, dtype=np.int8)
    not_weekday, holiday, outside_hours = window_masks(local, cfg)
    code[not_weekday] = _REASON_CODE[schema.NOT_WEEKDAY]
    code[holiday] = _REASON_CODE[schema.HOLIDAY]
    code[outside_hours] = _REASON_CODE[schema.OUTSIDE_HOURS]
    return code


#: The widest span of hours :func:`hourly_window_codes` makes a table for (11 years).
MAX_TABLE_HOURS = 100_000


def hourly_window_codes(
    t: FloatArray, src: Source, cfg: IngestConfig
) -> npt.NDArray[np.int8] | None:
    """Return :func:`window_codes` of the epoch seconds ``t`` (finite; local or UTC as ``src``
    says) by one lookup per row in a table of codes per hour, or None where that would not be
    exact: the window's hours not whole, a UTC offset in the span not a whole number of hours
    (the offset is constant within a UTC hour: :func:`cabbie.timezone.utc_offsets`), or a
    span of hours too wide. Then every row's local time lies in one local hour as its hour's
    start does, so the whole hour shares one code, and a table of them is exact."""
    if not len(t) or not all(float(h).is_integer() for h in cfg.hours):
        return None
    hours = np.floor(t / 3600.0).astype(np.int64)
    first, last = int(hours.min()), int(hours.max())
    if last - first >= MAX_TABLE_HOURS:
        return None
    starts = np.arange(first, last + 1, dtype=np.float64) * 3600.0
    offsets = np.zeros(len(starts), np.int64) if src.time_is_local else utc_offsets(starts, cfg.tz)
    if (offsets % 3600).any():
        return None
    return window_codes(starts + offsets, cfg)[hours - first]


def add_window_codes(
    parts: list[Part], codes: list[npt.NDArray[np.int8]], src: Source, cfg: IngestConfig
) -> None:
    """Give the rows of ``parts`` that passed the row checks (``codes`` -1) their time-window
    code, in place. The window needs no order and is the first step of :func:`reject_codes`,
    so applying it before the sort leaves every later step, and its result, as it was."""
    alive = [np.flatnonzero(c < 0) for c in codes]
    t: FloatArray = np.concatenate(
        [p.rows.t[a] for p, a in zip(parts, alive, strict=True)] or [np.zeros(0)]
    )
    window = hourly_window_codes(t, src, cfg)
    if window is None:
        local: FloatArray = t if src.time_is_local else t + utc_offsets(t, cfg.tz)
        window = window_codes(local, cfg)
    at = 0
    for c, a in zip(codes, alive, strict=True):
        c[a] = window[at : at + len(a)]
        at += len(a)


def source_trips(cand: pa.Table, keep: IntArray) -> tuple[BoolArray | None, IntArray | None]:
    """Return the occupancy flag and an integer code of the source trip key of the kept rows.

    Either is None when the source has none (the column is all NULL).
    """
    n = len(cand)
    occupied = None
    occ_col = cand.column("occupied")
    if occ_col.null_count < n:  # the source has an occupancy flag
        occupied = pc.fill_null(occ_col, False).to_numpy(zero_copy_only=False)[keep]
    trip_key = None
    key_col = cand.column("trip_key")
    if key_col.null_count < n:
        codes = pc.dictionary_encode(pc.fill_null(key_col, "")).combine_chunks().indices
        trip_key = codes.to_numpy(zero_copy_only=False).astype(np.int64)[keep]
    return occupied, trip_key


def match_trips(
    trip_no: IntArray,
    t: FloatArray,
    lon: FloatArray,
    lat: FloatArray,
    grid: Grid,
    min_cells: int,
    first_trip: int,
) -> Matched:
    """Place the fixes of each trip on the grid; keep trips of ``min_cells`` visits or more.

    Kept trips get ids ``first_trip, first_trip + 1, ...`` in trip-number order.
    """
    in_trip = np.flatnonzero(trip_no >= 0)
    y, x = grid.to_continuous(lon[in_trip], lat[in_trip])
    visits = cell_visits(trip_no[in_trip], t[in_trip], y, x)
    visits.fix = in_trip[visits.fix]  # the kept fix's row, not its place among those in trips
    n_raw = int(trip_no.max()) + 1 if len(trip_no) else 0
    n_cells = visits_per_trip(visits, n_raw)
    good = n_cells >= min_cells
    new_id = np.where(good, first_trip + np.cumsum(good) - 1, -1)
    # A fix in no trip reads the -1 appended past the ids (a batch may hold no trip at all).
    trip_id = np.append(new_id, -1)[np.where(trip_no >= 0, trip_no, len(new_id))]
    return Matched(visits, n_cells, good, new_id, trip_id)


class Counts:
    """Row accounting across batches: rows_in == rows_kept + sum(rejected)."""

    def __init__(self) -> None:
        self.rows_in = 0
        self.rows_kept = 0
        self.trips = 0
        self.moves = 0
        self.rejected: Counter[str] = Counter()
        self.stats: Counter[str] = Counter()

    def add(self, r: BatchResult) -> None:
        """Count a batch's kept rows, trips, moves and stats (its rows_in by the caller)."""
        self.rows_kept += len(r.points)
        self.trips += len(r.trips)
        self.moves += len(r.moves)
        self.stats.update(r.stats)

    def as_dict(self) -> dict[str, Any]:
        """Return the counts as recorded in the manifest's clean stage."""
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
