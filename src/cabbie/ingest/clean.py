"""Row-level cleaning of fixes sorted by (vehicle, time): vectorised, one reject reason per row.

Every function takes arrays of one chunk of whole vehicles, sorted by vehicle then time, with
``vid`` a non-decreasing vehicle number per row, and returns a boolean mask of the rows it
rejects. The caller applies them in the order of :data:`schema.REASONS`.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cabbie.ingest.config import IngestConfig

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_DAY = 86400


def window_masks(local_s: FloatArray, cfg: IngestConfig) -> tuple[BoolArray, BoolArray, BoolArray]:
    """Return (not_weekday, holiday, outside_hours) masks from local epoch seconds.

    Each row is in at most one mask, in that order.
    """
    day = np.floor(local_s / _DAY)
    not_weekday = np.zeros(local_s.shape, bool)
    holiday = np.zeros(local_s.shape, bool)
    if cfg.weekdays_only and len(day):
        # 1970-01-01 was a Thursday: (day + 3) % 7 gives Monday = 0 ... Sunday = 6. Look the
        # weekday up per calendar day (few) instead of a float modulo per fix (many).
        first = day.min()
        days = np.arange(first, day.max() + 1)
        index = (day - first).astype(np.int64)
        weekend = (days + 3) % 7 >= 5
        not_weekday = weekend[index]
        holiday = (np.isin(days, cfg.holiday_days) & ~weekend)[index]
    sod = local_s - day * _DAY
    lo, hi = cfg.hours
    outside = (sod < lo * 3600) | (sod >= hi * 3600)
    return not_weekday, holiday, outside & ~not_weekday & ~holiday


def duplicate_masks(
    vid: IntArray,
    t: FloatArray,
    lon: FloatArray,
    lat: FloatArray,
    rows: npt.NDArray[np.intp] | None = None,
) -> tuple[BoolArray, BoolArray]:
    """Return (duplicate, time_conflict) masks.

    Within a run of fixes of one vehicle at the same time, the first (in file order) is kept; a
    later one at the same position is a duplicate, at another position a time conflict.
    ``rows``: the rows of ``lon`` and ``lat`` that ``vid`` and ``t`` hold (default: all), so
    that positions are read only where two fixes share a time.
    """
    n = len(t)
    tie_start = np.ones(n, dtype=bool)
    if n > 1:
        tie_start[1:] = (vid[1:] != vid[:-1]) | (t[1:] != t[:-1])
    later = ~tie_start
    if not later.any():  # the common case: no two fixes of a vehicle share a timestamp
        return later, later.copy()
    first = np.maximum.accumulate(np.where(tie_start, np.arange(n), 0))
    tie = np.flatnonzero(later)
    a, b = (tie, first[tie]) if rows is None else (rows[tie], rows[first[tie]])
    same_pos = (lon[a] == lon[b]) & (lat[a] == lat[b])
    dup, conflict = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    dup[tie[same_pos]] = True
    conflict[tie[~same_pos]] = True
    return dup, conflict


def fast_segments(
    vid: IntArray, t: FloatArray, x: FloatArray, y: FloatArray, max_kmh: float
) -> BoolArray:
    """Return fast[i]: the segment from row i to row i+1 of the same vehicle beats ``max_kmh``."""
    if len(t) < 2:
        return np.zeros(0, dtype=bool)
    speed = segment_speed(t[:-1], x[:-1], y[:-1], t[1:], x[1:], y[1:])
    return (vid[1:] == vid[:-1]) & (speed > max_kmh / 3.6)


def fast_after_removal(
    fast: BoolArray,
    keep: npt.NDArray[np.intp],
    vid: IntArray,
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    max_kmh: float,
) -> BoolArray:
    """Return :func:`fast_segments` of the rows ``keep`` (sorted indices), reusing ``fast`` for
    the segments that removing rows did not change and computing only the new ones."""
    if len(keep) < 2:
        return np.zeros(0, dtype=bool)
    a, b = keep[:-1], keep[1:]
    out = fast[np.minimum(a, len(fast) - 1)] if len(fast) else np.zeros(len(a), dtype=bool)
    new = np.flatnonzero(b != a + 1)
    if len(new):
        na, nb = a[new], b[new]
        speed = segment_speed(t[na], x[na], y[na], t[nb], x[nb], y[nb])
        out[new] = (vid[na] == vid[nb]) & (speed > max_kmh / 3.6)
    return out


def speed_spikes(
    vid: IntArray,
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    max_kmh: float,
    fast: BoolArray | None = None,
) -> BoolArray:
    """Return the mask of spike fixes: reached and left faster than ``max_kmh``.

    ``x``, ``y``: positions in metres (:func:`grid.local_metres`); ``fast``: their
    :func:`fast_segments`, if already known. Interior spikes are removed in rounds (removing one
    can reveal the next, e.g. two garbage
    fixes in a row); then a vehicle's first or last fix is a spike if its one segment is too fast.
    A fast segment between two plausible fixes is not a spike: it is a jump that splits the trip.
    Time must be strictly increasing within a vehicle (apply duplicate_masks first).
    """
    vmax = max_kmh / 3.6
    n = len(t)
    spikes = np.zeros(n, dtype=bool)
    if n < 2:
        return spikes
    same = vid[1:] == vid[:-1]
    if fast is None:
        fast = fast_segments(vid, t, x, y, max_kmh)
    if not fast.any():
        return spikes
    # A fix can only turn out to be a spike near a fast segment, so the rounds run on windows of
    # +-_WINDOW rows around them (a tiny share of the rows), each window an island of its own.
    head = np.concatenate(([True], ~same))  # row starts its vehicle
    tail = np.concatenate((~same, [True]))
    sub, island = _windows(fast, head)
    gid = np.cumsum(island, dtype=np.int64)
    bad = spike_rounds(gid, t[sub], x[sub], y[sub], vmax, head[sub], tail[sub])
    # Exactness guard: a removal close to a window's cut edge could have cascaded past it;
    # redo such vehicles whole (rare).
    cut_start = island & ~head[sub]
    cut_end = np.concatenate((island[1:], [True])) & ~tail[sub]
    near_cut = _near(cut_start | cut_end, _WINDOW // 2)
    redo = np.unique(vid[sub[bad & near_cut]])
    spikes[sub[bad]] = True
    if len(redo):
        rows = np.flatnonzero(np.isin(vid, redo))
        spikes[rows] = spike_rounds(
            vid[rows], t[rows], x[rows], y[rows], vmax, head[rows], tail[rows]
        )
    return spikes


_WINDOW = 8


def _windows(fast: BoolArray, head: BoolArray) -> tuple[npt.NDArray[np.intp], BoolArray]:
    """Return the rows within +-_WINDOW rows of a fast segment, and which of them begin a window.

    A window begins after a gap in those rows or at a vehicle's first fix (``head``).
    """
    n = len(head)
    f = np.flatnonzero(fast)  # segment f -> f+1
    diff = np.zeros(n + 1, dtype=np.int64)
    np.add.at(diff, np.maximum(f - _WINDOW, 0), 1)
    np.add.at(diff, np.minimum(f + 1 + _WINDOW + 1, n), -1)
    sub = np.flatnonzero(np.cumsum(diff[:-1]) > 0)
    island = np.concatenate(([True], (np.diff(sub) != 1) | head[sub[1:]]))
    return sub, island


def _near(mask: BoolArray, k: int) -> BoolArray:
    """Return rows within ``k`` positions of a True in ``mask``."""
    out = mask.copy()
    for s in range(1, k + 1):
        out[s:] |= mask[:-s]
        out[:-s] |= mask[s:]
    return out


def spike_rounds(
    gid: IntArray,
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    vmax: float,
    head: BoolArray,
    tail: BoolArray,
) -> BoolArray:
    """Return the spikes found by the removal rounds run on every row of groups ``gid``.

    ``head``/``tail``: the row is a vehicle's first / last fix (the edge rule applies to real
    vehicle ends only, not to a window's cut). :func:`speed_spikes` runs this on windows around
    fast segments; run on whole vehicles it is the reference that the windows must equal.
    """
    n = len(t)
    gstart = np.concatenate(([True], gid[1:] != gid[:-1]))
    gno = np.cumsum(gstart) - 1
    g_head = head[gstart]  # the group begins at its vehicle's first fix
    g_tail = tail[np.concatenate((gstart[1:], [True]))]
    alive = np.ones(n, dtype=bool)
    for _ in range(50):  # each round removes at least one fix; real data needs two or three
        idx = np.flatnonzero(alive)
        fast_in, starts = _fast_in(idx, gid, t, x, y, vmax)
        ends = np.append(starts[1:], True)
        fast_out = np.append(fast_in[1:], False) & ~ends
        bad = fast_in & fast_out
        if not bad.any():
            bad = _excursions(idx, fast_in, gid, t, x, y, vmax)
        if not bad.any():
            v_start = starts & g_head[gno[idx]]
            v_end = ends & g_tail[gno[idx]]
            edge = (v_start & fast_out) | (v_end & fast_in & ~starts)
            # A two-fix vehicle with one fast segment: drop its second fix, not both.
            pair = v_start & np.append(v_end[1:], False) & fast_out
            alive[idx[edge & ~pair]] = False
            break
        alive[idx[bad]] = False
    return ~alive


def _excursions(
    idx: npt.NDArray[np.intp],
    fast_in: BoolArray,
    vid: IntArray,
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    vmax: float,
    max_len: int = 3,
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
    idx: npt.NDArray[np.intp],
    vid: IntArray,
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    vmax: float,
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
    t0: FloatArray,
    x0: FloatArray,
    y0: FloatArray,
    t1: FloatArray,
    x1: FloatArray,
    y1: FloatArray,
) -> FloatArray:
    """Return the speed in m/s between paired fixes in metres (inf for dt = 0 with movement)."""
    dist = np.hypot(x1 - x0, y1 - y0)
    dt = t1 - t0
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = dist / dt  # exact where dt > 0; the few others (a vehicle's edge) are set next
    later = dt > 0
    if not later.all():
        stuck = ~later
        speed[stuck] = np.where(dist[stuck] > 0, np.inf, 0.0)
    return speed
