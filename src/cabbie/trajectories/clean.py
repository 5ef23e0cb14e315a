"""Row-level cleaning of fixes sorted by (vehicle, time): vectorised, one reject reason per row.

Every function takes arrays of one chunk of whole vehicles, sorted by vehicle then time, with
``vid`` a non-decreasing vehicle number per row, and returns a boolean mask of the rows it
rejects. The caller applies them in the order of :data:`schema.REASONS`.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cabbie.config import IngestConfig

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_DAY = 86400


def window_masks(local_s: FloatArray, cfg: IngestConfig) -> tuple[BoolArray, BoolArray]:
    """Return (not_weekday, outside_hours) masks from local epoch seconds."""
    day = np.floor(local_s / _DAY)
    # 1970-01-01 was a Thursday: (day + 3) % 7 gives Monday = 0 ... Sunday = 6.
    not_weekday = ((day + 3) % 7 >= 5) if cfg.weekdays_only else np.zeros(local_s.shape, bool)
    sod = local_s - day * _DAY
    lo, hi = cfg.hours
    outside = (sod < lo * 3600) | (sod >= hi * 3600)
    return not_weekday, outside & ~not_weekday


def duplicate_masks(
    vid: IntArray, t: FloatArray, lon: FloatArray, lat: FloatArray
) -> tuple[BoolArray, BoolArray]:
    """Return (duplicate, time_conflict) masks.

    Within a run of fixes of one vehicle at the same time, the first (in file order) is kept; a
    later one at the same position is a duplicate, at another position a time conflict.
    """
    n = len(t)
    tie_start = np.ones(n, dtype=bool)
    if n > 1:
        tie_start[1:] = (vid[1:] != vid[:-1]) | (t[1:] != t[:-1])
    first = np.maximum.accumulate(np.where(tie_start, np.arange(n), 0))
    later = ~tie_start
    same_pos = (lon == lon[first]) & (lat == lat[first])
    return later & same_pos, later & ~same_pos


def speed_spikes(
    vid: IntArray, t: FloatArray, x: FloatArray, y: FloatArray, max_kmh: float
) -> BoolArray:
    """Return the mask of spike fixes: reached and left faster than ``max_kmh``.

    ``x``, ``y``: positions in metres (:func:`grid.local_metres`).
    Interior spikes are removed in rounds (removing one can reveal the next, e.g. two garbage
    fixes in a row); then a vehicle's first or last fix is a spike if its one segment is too fast.
    A fast segment between two plausible fixes is not a spike: it is a jump that splits the trip.
    Time must be strictly increasing within a vehicle (apply duplicate_masks first).
    """
    n = len(t)
    alive = np.ones(n, dtype=bool)
    vmax = max_kmh / 3.6
    for _ in range(50):  # each round removes at least one fix; real data needs two or three
        idx = np.flatnonzero(alive)
        fast_in, starts = _fast_in(idx, vid, t, x, y, vmax)
        ends = np.append(starts[1:], True)
        fast_out = np.append(fast_in[1:], False) & ~ends
        bad = fast_in & fast_out
        if not bad.any():
            bad = _excursions(idx, fast_in, vid, t, x, y, vmax)
        if not bad.any():
            edge = (starts & fast_out) | (ends & fast_in & ~starts)
            # A two-fix vehicle with one fast segment: drop its second fix, not both.
            pair = starts & np.append(ends[1:], False) & fast_out
            alive[idx[edge & ~pair]] = False
            break
        alive[idx[bad]] = False
    return ~alive


def _excursions(
    idx: npt.NDArray[np.intp], fast_in: BoolArray, vid: IntArray, t: FloatArray, x: FloatArray,
    y: FloatArray, vmax: float, max_len: int = 3,
) -> BoolArray:
    """Return a mask over ``idx`` of short runs (<= max_len fixes) entered and left too fast,
    whose fixes before and after are plausible neighbours: a burst of garbage, not a jump."""
    bad = np.zeros(len(idx), dtype=bool)
    f = np.flatnonzero(fast_in)
    if len(f) < 2:
        return bad
    p, q = f[:-1], f[1:]
    ok = (q - p <= max_len) & (vid[idx[p - 1]] == vid[idx[q]])
    p, q = p[ok], q[ok]
    a, b = idx[p - 1], idx[q]
    back = segment_speed(t[a], x[a], y[a], t[b], x[b], y[b]) <= vmax
    p, q = p[back], q[back]
    diff = np.zeros(len(idx) + 1, dtype=np.int64)
    np.add.at(diff, p, 1)
    np.add.at(diff, q, -1)
    return np.cumsum(diff[:-1]) > 0


def _fast_in(
    idx: npt.NDArray[np.intp], vid: IntArray, t: FloatArray, x: FloatArray,
    y: FloatArray, vmax: float,
) -> tuple[BoolArray, BoolArray]:
    """Return (segment into each listed fix is too fast, fix starts a vehicle) for ``idx``."""
    starts = np.ones(len(idx), dtype=bool)
    fast = np.zeros(len(idx), dtype=bool)
    if len(idx) > 1:
        a, b = idx[:-1], idx[1:]
        starts[1:] = vid[b] != vid[a]
        speed = segment_speed(t[a], x[a], y[a], t[b], x[b], y[b])
        fast[1:] = (speed > vmax) & ~starts[1:]
    return fast, starts


def segment_speed(
    t0: FloatArray, x0: FloatArray, y0: FloatArray, t1: FloatArray, x1: FloatArray, y1: FloatArray,
) -> FloatArray:
    """Return the speed in m/s between paired fixes given in metres (inf for dt = 0 with movement)."""
    dist = np.hypot(x1 - x0, y1 - y0)
    dt = t1 - t0
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dt > 0, dist / np.where(dt > 0, dt, 1), np.where(dist > 0, np.inf, 0.0))
