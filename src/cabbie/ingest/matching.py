"""Trip fixes -> cell visits -> moves: a pure, vectorised function of one partition of trips.

Consecutive fixes of a trip that lie in cells more than one step apart (sparse sampling) are
joined by an 8-connected line of cells (a DDA over the cell indices: the major axis advances one
cell per step, the minor one by rounding). The time a cell is entered is interpolated along the
segment by distance, at the exact point where the segment crosses the major-axis cell boundary.
A move leaves a cell for one of its 8 neighbours; its traverse time is the time spent in the cell
before leaving. The first cell of a trip was entered before the trip began, so its traverse time
is unknown (NaN): it is still a driving decision, but it never enters a traverse-time map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cabbie.grid import direction_of

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


@dataclass
class Visits:
    """Ordered cell visits of each trip: visit v of trip ``trip[v]`` entered at ``t_enter[v]``,
    made by fix ``fix[v]`` (a trip's first fix, or the fix ending the segment that crossed into
    the cell: a visit depends on that fix and the one before it only)."""

    trip: IntArray
    row: npt.NDArray[np.int32]
    col: npt.NDArray[np.int32]
    t_enter: FloatArray
    fix: IntArray

    def __len__(self) -> int:
        return len(self.trip)


@dataclass
class Moves:
    """One row per cell-to-neighbour move (the rows of moves.parquet, before ids and slots)."""

    trip: IntArray
    step: IntArray  # index of the move within its trip, from 0
    t_enter: FloatArray
    row: npt.NDArray[np.int32]
    col: npt.NDArray[np.int32]
    direction: npt.NDArray[np.int8]
    traverse_s: FloatArray  # NaN for a trip's first cell (entered before the trip started)

    def __len__(self) -> int:
        return len(self.trip)


def cell_visits(trip: IntArray, t: FloatArray, y: FloatArray, x: FloatArray) -> Visits:
    """Return the ordered cell visits of the trips.

    ``trip``: non-decreasing trip number per fix (fixes of a trip contiguous, sorted by time);
    ``y``, ``x``: fractional (row, col) grid coordinates (``Grid.to_continuous``).
    """
    r = np.floor(y).astype(np.int64)
    c = np.floor(x).astype(np.int64)
    n = len(t)
    first = np.ones(n, dtype=bool)
    first[1:] = trip[1:] != trip[:-1]
    dr = np.zeros(n, dtype=np.int64)
    dc = np.zeros(n, dtype=np.int64)
    dr[1:], dc[1:] = r[1:] - r[:-1], c[1:] - c[:-1]
    dr[first] = 0
    dc[first] = 0
    steps = np.maximum(np.abs(dr), np.abs(dc))  # cells crossed on the segment ending at fix i

    count = first.astype(np.int64) + steps
    end = np.cumsum(count)
    start = end - count
    total = int(end[-1]) if n else 0
    v_trip = np.empty(total, dtype=np.int64)
    v_row = np.empty(total, dtype=np.int32)
    v_col = np.empty(total, dtype=np.int32)
    v_t = np.empty(total, dtype=np.float64)
    v_fix = np.empty(total, dtype=np.int64)

    f = np.flatnonzero(first)
    v_trip[start[f]], v_row[start[f]], v_col[start[f]], v_t[start[f]] = trip[f], r[f], c[f], t[f]
    v_fix[start[f]] = f

    seg = np.repeat(np.arange(n), steps)  # fix index that each crossing's segment ends at
    k = np.arange(len(seg)) - np.repeat(np.cumsum(steps) - steps, steps) + 1  # 1..steps
    i0, i1, ns = seg - 1, seg, steps[seg]
    cr = r[i0] + np.floor(k * dr[seg] / ns + 0.5).astype(np.int64)
    cc = c[i0] + np.floor(k * dc[seg] / ns + 0.5).astype(np.int64)
    rows_major = np.abs(dr[seg]) >= np.abs(dc[seg])
    u0 = np.where(rows_major, y[i0], x[i0])
    u1 = np.where(rows_major, y[i1], x[i1])
    a0 = np.where(rows_major, r[i0], c[i0])
    boundary = np.where(u1 > u0, a0 + k, a0 - k + 1)
    frac = np.clip((boundary - u0) / (u1 - u0), 0.0, 1.0)
    pos = start[seg] + first[seg] + k - 1
    v_trip[pos], v_row[pos], v_col[pos] = trip[seg], cr, cc
    v_t[pos] = t[i0] + frac * (t[i1] - t[i0])
    v_fix[pos] = seg
    return Visits(v_trip, v_row, v_col, v_t, v_fix)


def visits_per_trip(visits: Visits, n_trips: int) -> IntArray:
    """Return the number of cell visits of each trip number 0 .. n_trips-1."""
    return np.bincount(visits.trip, minlength=n_trips).astype(np.int64)


def moves_from_visits(visits: Visits) -> Moves:
    """Return the moves between consecutive visits of the same trip."""
    trip = visits.trip
    n = len(trip)
    if n < 2:
        z = np.zeros(0, dtype=np.int64)
        return Moves(
            z,
            z,
            z.astype(float),
            z.astype(np.int32),
            z.astype(np.int32),
            z.astype(np.int8),
            z.astype(float),
        )
    cont = trip[1:] == trip[:-1]  # visit v is followed by visit v+1 of the same trip
    src = np.flatnonzero(cont)
    first = np.ones(n, dtype=bool)
    first[1:] = ~cont
    visit_no = np.arange(n) - np.maximum.accumulate(np.where(first, np.arange(n), 0))
    d = direction_of(visits.row[src + 1] - visits.row[src], visits.col[src + 1] - visits.col[src])
    traverse = visits.t_enter[src + 1] - visits.t_enter[src]
    traverse = np.where(first[src], np.nan, traverse)
    return Moves(
        trip=trip[src],
        step=visit_no[src],
        t_enter=visits.t_enter[src],
        row=visits.row[src],
        col=visits.col[src],
        direction=d,
        traverse_s=traverse,
    )
