"""The live state: fleet fixes in, traverse-time maps out, by the batch ingest's own rules.

:meth:`LiveState.apply` takes one batch of fixes (:class:`cabbie.live.fixes.FixBatch`):

1. The row checks that need no order, in the ingest's order and with its reasons
   (``byvehicle.sql_reasons``: unparseable, invalid_time, invalid_coordinate, outside_bbox;
   a fix more than ``MAX_AHEAD_S`` ahead of the time the batch was received is an
   ``invalid_time`` too), then the time window (``batch.window_codes``). These are final at once.
2. What only a stream has: ``late`` (more than ``lateness_s`` behind the newest fix already
   applied: its slot's maps and forecasts are made), ``out_of_order`` (older than what its
   vehicle has settled, below), ``duplicate`` / ``time_conflict`` (the same vehicle and time as
   a settled fix: the ingest's rule, the first one kept).
3. The rest joins its vehicle's pending fixes, and every vehicle the batch touched (or whose
   fixes went quiet for longer than ``--gap``) is cleaned, split into trips and matched again by
   ``ingest.batch.clean_split_match``, the arrays the batch ingest's ``process_vehicles`` makes
   its tables from, sorted by (vehicle, time, arrival) as the ingest sorts by (vehicle, time,
   file, line); but only from the fix before its *anchor* on.

A vehicle's anchor is its last fix behind ``FIREWALL`` slow segments between kept fixes: the
cleaning never removes such a run, whatever comes before or after it (a spike is reached and
left too fast, a burst holds at most 3 fixes, the edge rule needs a fast segment), so every fix
up to the anchor is final (counted, kept or rejected with its reason), and the fixes after it
clean as over the whole day with the fix before the anchor as their only context. The trip
split is a rule of neighbours (an occupancy change, a gap, a fast segment), so the trip through
the anchor goes on as it would; it is not matched again: the cell visit holding the anchor is
carried in and the window's visits made after the anchor follow it (``moves_from_visits`` times
the move out of it from its own entry). A trip's moves made up to the anchor are in the maps
for good once it has ``min_cells`` visits; the others provisionally (replaced each time their
vehicle is processed again), so a fix reaches the maps in the batch that brings it. A trip
counts once a final kept fix follows it, or its vehicle has been quiet for longer than
``--gap`` (then every fix of the vehicle settles: its last are cleaned as a vehicle's last).
``received == kept + rejected + pending``.

The maps hold, per local day and slot, the sum (integer nanoseconds: adding and removing
provisional moves is exact) and the count of the traverse times of the moves that entered a
cell in that slot: their mean is the batch ingest's ``ttm`` (``--ttm-stat mean``). The "last 5
minutes" map holds the moves that left their cell within ``WINDOW_S`` of the newest fix.

The state is a function of the batches applied, in order (no wall clock: the receipt time is
part of the batch), so the journal of batches rebuilds it exactly (:mod:`cabbie.live.journal`),
and so does a snapshot of its arrays (``to_arrays``) followed by the journal's tail.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.ingest import schema
from cabbie.ingest.batch import clean_split_match, window_codes
from cabbie.ingest.byvehicle import FileRows, sql_reasons
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.matching import Moves, Visits, moves_from_visits
from cabbie.ingest.readers import Source
from cabbie.ingest.tables import day_slot
from cabbie.live.fixes import FixBatch
from cabbie.maps import EPOCH_DAY
from cabbie.timezone import utc_offsets

#: Fixes kept as context for a vehicle gone quiet (its next fixes are cleaned after them), and
#: settled fixes held per vehicle at least, to tell a resent one (``duplicate``).
CONTEXT = 16
#: Kept rows joined by this many slow segments in a row are a firewall: the cleaning never
#: removes one of them, whatever comes before or after (a spike is reached and left too fast,
#: a burst is at most 3 fixes), so every fix up to the last of them is final; a batch cleans a
#: vehicle again only from the fix before it (:meth:`LiveState._anchors`).
FIREWALL = 3
#: The "last 5 minutes" map's window.
WINDOW_S = 300.0
#: A fix this far ahead of the time its batch was received is refused (``invalid_time``): a
#: wrong clock would otherwise move the stream's time, and make every other fix ``late``.
MAX_AHEAD_S = 300.0
#: The stream's own reject reasons (``duplicate`` and ``time_conflict`` are the ingest's).
LATE, OUT_OF_ORDER = "late", "out_of_order"
REASONS = (*schema.REASONS, LATE, OUT_OF_ORDER)
_CODE = {r: i for i, r in enumerate(REASONS)}
_SOURCE = Source("live", ["live"])
_NS = 1e9
_HELD = ("vid", "t", "lon", "lat")


class LiveError(CabbieError):
    """The live state cannot serve this run (another ``--ttm-stat``, a damaged journal)."""


@dataclass
class _Moves:
    """Moves as map keys: local day number, flat (slot, dir, row, col), nanoseconds, exit time."""

    day: npt.NDArray[np.int64]
    key: npt.NDArray[np.int64]
    ns: npt.NDArray[np.int64]
    exit_t: npt.NDArray[np.float64]

    @staticmethod
    def empty() -> _Moves:
        z = np.zeros(0, np.int64)
        return _Moves(z, z, z, np.zeros(0))

    def take(self, mask: npt.NDArray[np.bool_]) -> _Moves:
        return _Moves(self.day[mask], self.key[mask], self.ns[mask], self.exit_t[mask])

    @staticmethod
    def concat(parts: list[_Moves]) -> _Moves:
        if not parts:
            return _Moves.empty()
        return _Moves(
            np.concatenate([p.day for p in parts]),
            np.concatenate([p.key for p in parts]),
            np.concatenate([p.ns for p in parts]),
            np.concatenate([p.exit_t for p in parts]),
        )

    def __len__(self) -> int:
        return len(self.key)


@dataclass
class _Window:
    """The touched vehicles' rows as cleaned, split and matched together (``w.`` below)."""

    vid: npt.NDArray[np.int64]
    t: npt.NDArray[np.float64]
    code: npt.NDArray[np.int64]  # reject code, -1 kept
    seg: npt.NDArray[np.int64]  # segment (trip before the min-cells rule), -1 none
    group: npt.NDArray[np.int64]  # row -> vehicle group
    start: npt.NDArray[np.int64]  # per group: first row, end
    end: npt.NDArray[np.int64]
    gv: npt.NDArray[np.int64]  # per group: vehicle
    old: npt.NDArray[np.int64]  # per group: the anchor, the last settled row (start - 1: none)
    stale: npt.NDArray[np.bool_]  # per group: quiet (or flushed): everything settles
    slow: npt.NDArray[np.bool_]  # row i and i - 1: kept, one vehicle's, a slow segment
    on: npt.NDArray[np.bool_]  # per group: its anchor is inside an open trip
    kept: npt.NDArray[np.int64]  # the kept rows (res.points' rows)
    visits: Visits  # every segment's visits, ``fix`` the kept fix that made each


@dataclass
class _Stitched:
    """The visits of the segments still open to change (numbered as the window's)."""

    visits: Visits  # ``fix``: the window row that made each
    kind: npt.NDArray[np.int8]  # 0 a stand-in, 1 carried from before, 2 made in this window
    live: npt.NDArray[np.bool_]  # per segment: still the live state's (begins after the anchor)
    is_sa: npt.NDArray[np.bool_]  # per segment: the open trip through its vehicle's anchor
    first_row: npt.NDArray[np.int64]  # per segment
    last_row: npt.NDArray[np.int64]


class LiveState:
    """Fixes applied batch by batch; maps per day and slot, counted like the batch ingest."""

    def __init__(self, grid: Grid, cfg: IngestConfig, *, lateness_s: float | None = None) -> None:
        if cfg.ttm_stat != "mean":
            raise LiveError(
                f"--live keeps mean traverse times; this run's maps use --ttm-stat {cfg.ttm_stat}"
            )
        self.grid, self.cfg = grid, cfg
        self.lateness_s = float(cfg.slot_s if lateness_s is None else lateness_s)
        self.shape = (cfg.n_slots, 8, grid.rows, grid.cols)
        self.size = int(np.prod(self.shape))
        self.names: list[str] = []
        self.vid_of: dict[str, int] = {}
        self._dict = pa.array([], pa.string())
        # Pending fixes (all vehicles), with whether each was counted (a settled context fix).
        self.p_vid = np.zeros(0, np.int64)
        self.p_t = np.zeros(0)
        self.p_lon = np.zeros(0)
        self.p_lat = np.zeros(0)
        self.p_occ = np.zeros(0, np.int8)
        self.p_seq = np.zeros(0, np.int64)
        self.p_counted = np.zeros(0, bool)
        # Per vehicle: the time of its last settled fix, of its newest pending one.
        self.frontier = np.zeros(0)
        self.last_t = np.zeros(0)
        # Per vehicle, when its anchor is inside an open trip: the cell visit holding it.
        self.ov_on = np.zeros(0, bool)
        self.ov_row = np.zeros(0, np.int64)
        self.ov_col = np.zeros(0, np.int64)
        self.ov_t = np.zeros(0)
        # Settled fixes no longer matched again, kept to tell a resent fix (``_remember``).
        self.held: list[tuple[np.ndarray, ...]] = []
        self.n_held = 0
        self.provisional = _Moves.empty()  # the open trips' moves, and their vehicles
        self.provisional_vid = np.zeros(0, np.int64)
        self.sums: dict[int, npt.NDArray[np.int64]] = {}  # day number -> [size] ns
        self.counts: dict[int, npt.NDArray[np.int32]] = {}
        self.recent = _Moves.empty()  # committed moves that left their cell lately
        self.seq = 0  # fixes received
        self.watermark = -np.inf  # the newest fix applied (UTC s)
        self.received_at = -np.inf  # when the last batch was received (its own clock)
        self.batches = 0
        self.tally: Counter[str] = Counter()  # kept, rejected reasons, trips, moves
        #: Called with each processed window before it settles (the road state's trips:
        #: ``cabbie.live.roads``); a function of the window, so it keeps the state's rules.
        self.on_window: Callable[[_Window, _Stitched, np.ndarray, np.ndarray], None] | None = None

    # --- applying a batch ---------------------------------------------------------------------

    def apply(self, batch: FixBatch, received_at: float) -> dict[str, Any]:
        """Apply one batch received at ``received_at`` (UTC epoch s); return what became of
        its fixes now (rejected at once by reason, pending) and the state's totals."""
        n = len(batch)
        code = self._row_codes(batch, received_at)
        vid = self._vehicle_ids(batch.vehicle, code < 0)
        self._stream_codes(batch, vid, code)
        ok = np.flatnonzero(code < 0)
        now_rejected = Counter(REASONS[c] for c in code[code >= 0].tolist())
        self.tally.update(now_rejected)
        self.tally["received"] += n
        seq = self.seq + np.arange(n)
        self.seq += n
        self.batches += 1
        self.received_at = max(self.received_at, received_at)
        if len(ok):
            self._append(vid[ok], batch, ok, seq[ok])
            self.watermark = max(self.watermark, float(batch.t[ok].max()))
        self._process(np.unique(vid[ok]))
        return {
            "received": n,
            "accepted": len(ok),
            "rejected": dict(sorted(now_rejected.items())),
            "watermark": self.watermark if np.isfinite(self.watermark) else None,
        }

    def _row_codes(self, b: FixBatch, received_at: float) -> npt.NDArray[np.int8]:
        """The row checks (the ingest's, in its order) and the time window: final at once."""
        n = len(b)
        rows = FileRows(
            line=np.arange(n),
            t=b.t,
            lon=b.lon,
            lat=b.lat,
            occupied=b.occupied,
            null={
                "vehicle": b.vehicle == "",
                "t": np.isnan(b.t),
                "lon": np.isnan(b.lon),
                "lat": np.isnan(b.lat),
            },
            raw=[],
            reason=np.full(n, -1, np.int8),
        )
        code = sql_reasons(rows, self.grid).astype(np.int8)
        with np.errstate(invalid="ignore"):
            ahead = (code < 0) & (b.t > received_at + MAX_AHEAD_S)
        code[ahead] = _CODE[schema.INVALID_TIME]
        alive = np.flatnonzero(code < 0)
        if len(alive):
            t = b.t[alive]
            code[alive] = window_codes(t + utc_offsets(t, self.cfg.tz), self.cfg)
        return code

    def _vehicle_ids(self, vehicle: np.ndarray, alive: np.ndarray) -> npt.NDArray[np.int64]:
        vid = np.full(len(vehicle), -1, np.int64)
        at = np.flatnonzero(alive)
        if not len(at):
            return vid
        names, first, inverse = np.unique(vehicle[at], return_index=True, return_inverse=True)
        new = False
        ids = np.empty(len(names), np.int64)
        for k in np.argsort(first, kind="stable").tolist():  # new ones numbered as they come
            v = self.vid_of.get(names[k])
            if v is None:
                v = self.vid_of[names[k]] = len(self.names)
                self.names.append(names[k])
                new = True
            ids[k] = v
        vid[at] = ids[inverse.reshape(-1)]
        if new:
            grow = len(self.names) - len(self.frontier)
            self.frontier = np.append(self.frontier, np.full(grow, -np.inf))
            self.last_t = np.append(self.last_t, np.full(grow, -np.inf))
            self.ov_on = np.append(self.ov_on, np.zeros(grow, bool))
            self.ov_row = np.append(self.ov_row, np.zeros(grow, np.int64))
            self.ov_col = np.append(self.ov_col, np.zeros(grow, np.int64))
            self.ov_t = np.append(self.ov_t, np.zeros(grow))
            self._dict = pa.array(self.names, pa.string())
        return vid

    def _stream_codes(self, b: FixBatch, vid: np.ndarray, code: npt.NDArray[np.int8]) -> None:
        """``late`` and the fixes at or before their vehicle's settled frontier."""
        alive = np.flatnonzero(code < 0)
        if not len(alive):
            return
        t = b.t[alive]
        late = t < self.watermark - self.lateness_s
        code[alive[late]] = _CODE[LATE]
        alive = alive[~late]
        behind = alive[b.t[alive] <= self.frontier[vid[alive]]]
        if len(behind):  # rare: a resent or reordered fix
            h_vid, h_t, lon, lat = self.history()
        for i in behind.tolist():
            v, ti = int(vid[i]), float(b.t[i])
            mine = np.flatnonzero((h_vid == v) & (h_t == ti))
            if not len(mine):
                code[i] = _CODE[OUT_OF_ORDER]
            elif ((lon[mine] == b.lon[i]) & (lat[mine] == b.lat[i])).any():
                code[i] = _CODE[schema.DUPLICATE]
            else:
                code[i] = _CODE[schema.TIME_CONFLICT]

    def _append(self, vid: np.ndarray, b: FixBatch, rows: np.ndarray, seq: np.ndarray) -> None:
        self.p_vid = np.concatenate([self.p_vid, vid])
        self.p_t = np.concatenate([self.p_t, b.t[rows]])
        self.p_lon = np.concatenate([self.p_lon, b.lon[rows]])
        self.p_lat = np.concatenate([self.p_lat, b.lat[rows]])
        self.p_occ = np.concatenate([self.p_occ, b.occupied[rows]])
        self.p_seq = np.concatenate([self.p_seq, seq])
        self.p_counted = np.concatenate([self.p_counted, np.zeros(len(vid), bool)])
        np.maximum.at(self.last_t, vid, b.t[rows])

    def flush(self) -> None:
        """Settle every pending fix and trip, as at the end of the input (the end of a day)."""
        self._process(self._waiting(), flush=True)

    def _waiting(self) -> np.ndarray:
        """Return the vehicles with fixes or a trip not yet settled."""
        return np.union1d(self.p_vid[~self.p_counted], np.flatnonzero(self.ov_on))

    # --- cleaning, trips and moves of the touched vehicles -----------------------------------

    def _process(self, touched: np.ndarray, *, flush: bool = False) -> None:
        quiet = np.flatnonzero(self.last_t < self.watermark - self.cfg.gap_s)
        if len(quiet):  # vehicles gone quiet with fixes still pending: their trips are over
            touched = np.union1d(touched, np.intersect1d(quiet, self._waiting()))
        if not len(touched):
            return
        rows = np.flatnonzero(np.isin(self.p_vid, touched))
        rows = rows[np.lexsort((self.p_seq[rows], self.p_t[rows], self.p_vid[rows]))]
        w = self._window(rows, flush)
        sv = self._stitched(w)
        new = self._anchors(w, sv)
        self._moves_and_trips(w, sv, new)
        if self.on_window is not None:
            self.on_window(w, sv, rows, new)
        self._settle(w, sv, rows, new)

    def _window(self, rows: np.ndarray, flush: bool) -> _Window:
        """Clean, split and match the rows (each touched vehicle's) by the ingest's function."""
        c = clean_split_match(self._candidates(rows), _SOURCE, self.grid, self.cfg, 0)
        vid, t = self.p_vid[rows], self.p_t[rows]
        n = len(rows)
        seg = np.full(n, -1, np.int64)
        seg[c.keep] = c.segment
        start = np.flatnonzero(np.diff(vid, prepend=-1))  # each vehicle's first row
        end = np.append(start[1:], n)
        group = np.cumsum(np.diff(vid, prepend=-1) != 0) - 1  # row -> vehicle group
        counted = self.p_counted[rows]  # the settled rows: each vehicle's first ones
        old = start - 1 + np.bincount(group, weights=counted, minlength=len(start)).astype(int)
        stale = flush | (t[end - 1] < self.watermark - self.cfg.gap_s)
        # Consecutive kept rows of a vehicle joined by a slow segment (the cleaning's own
        # test); only with an occupancy flag (a stay split is no rule of neighbours: without
        # one a trip settles when its vehicle is quiet).
        slow = np.zeros(n, bool)
        if c.occupied is not None and len(c.keep) > 1:
            a, b = c.keep[:-1], c.keep[1:]
            ok = (b == a + 1) & (group[b] == group[a]) & ~c.fast
            slow[b[ok]] = True
        gv = vid[start]
        return _Window(
            vid=vid,
            t=t,
            code=c.code.astype(np.int64),
            seg=seg,
            group=group,
            start=start,
            end=end,
            gv=gv,
            old=old,
            stale=stale,
            slow=slow,
            on=self.ov_on[gv] & (old >= start),
            kept=c.keep,
            visits=c.matched.visits,
        )

    def _stitched(self, w: _Window) -> _Stitched:
        """The visits of the trips that are still open to change: those that begin after their
        vehicle's anchor, and the open trip through the anchor, whose visits up to it were
        matched before: the visit holding the anchor (the only one a later fix can extend) is
        carried in, followed by the window's visits made after the anchor."""
        v, n = w.visits, len(w.vid)
        vrow = w.kept[v.fix]  # the window row that made each visit
        nseg = int(w.seg.max()) + 1 if len(w.seg) and w.seg.max() >= 0 else 0
        in_seg = np.flatnonzero(w.seg >= 0)
        first_row = np.full(nseg, n - 1, np.int64)
        np.minimum.at(first_row, w.seg[in_seg], in_seg)
        last_row = np.full(nseg, -1, np.int64)
        np.maximum.at(last_row, w.seg[in_seg], in_seg)
        g_on = np.flatnonzero(w.on)
        sa = w.seg[w.old[g_on]]  # the segment through each anchor of an open trip
        if (sa < 0).any():
            raise AssertionError("an open trip's anchor is in no segment")
        is_sa = np.zeros(nseg, bool)
        is_sa[sa] = True
        live = (first_row > w.old[w.group[first_row]]) | is_sa
        take = live[v.trip] & (~is_sa[v.trip] | (vrow > w.old[w.group[vrow]]))
        k, gv = len(g_on), w.gv[g_on]
        # The carried visit goes in twice, the first copy standing in for the visit before it,
        # so that ``moves_from_visits`` times the move out of the carried one from its own
        # entry (the stand-in's move is dropped).
        trip = np.concatenate([sa, sa, v.trip[take]])
        made_by = np.concatenate([w.old[g_on], w.old[g_on], vrow[take]])
        kind = np.concatenate(
            [np.zeros(k, np.int8), np.ones(k, np.int8), np.full(int(take.sum()), 2, np.int8)]
        )
        order = np.lexsort((made_by, trip))  # stable: the stand-in, the carried visit, the new
        row = np.concatenate([self.ov_row[gv], self.ov_row[gv], v.row[take]])
        col = np.concatenate([self.ov_col[gv], self.ov_col[gv], v.col[take]])
        t_enter = np.concatenate([self.ov_t[gv], self.ov_t[gv], v.t_enter[take]])
        visits = Visits(
            trip[order],
            row[order].astype(np.int32),
            col[order].astype(np.int32),
            t_enter[order],
            made_by[order],
        )
        return _Stitched(visits, kind[order], live, is_sa, first_row, last_row)

    def _anchors(self, w: _Window, sv: _Stitched) -> np.ndarray:
        """Return each vehicle's new anchor: the last row that no later fix can change (its
        cleaning, its trip, the visits it made), the last row of a quiet vehicle; or the old
        anchor (start - 1: none)."""
        n = len(w.vid)
        # Rows r - FIREWALL .. r, kept, with slow segments between them, are never removed by
        # the spike rounds whatever follows or precedes them: every row up to r is final.
        fw = w.slow.copy()
        for k in range(1, FIREWALL):
            fw[k:] &= w.slow[:-k]
            fw[:k] = False
        # An anchor inside a new trip needs its min-cells rule decided: min_cells visits made.
        ok = fw & (np.arange(n) > w.old[w.group])
        segs = np.maximum(w.seg, 0)
        if len(sv.live):
            new_trip = (w.seg >= 0) & sv.live[segs] & ~sv.is_sa[segs]
            made = np.bincount(sv.visits.fix[sv.kind == 2], minlength=n)  # visits per row
            cum = np.cumsum(made)
            first = sv.first_row[segs]
            upto = cum - cum[first] + made[first]  # the row's trip's visits up to it
            ok &= ~new_trip | (upto >= self.cfg.min_cells)
        new = w.old.copy()
        at = np.flatnonzero(ok)
        np.maximum.at(new, w.group[at], at)
        new[w.stale] = w.end[w.stale] - 1
        return new

    def _moves_and_trips(self, w: _Window, sv: _Stitched, new: np.ndarray) -> None:
        """Commit the moves no later fix can change, the open trips' others provisionally."""
        vs = sv.visits
        mv = moves_from_visits(vs)
        src = np.flatnonzero(vs.trip[1:] == vs.trip[:-1])  # each move's visit (as made there)
        real = sv.kind[src] != 0  # not the stand-in's
        g = w.group[sv.first_row[mv.trip]]
        final = w.stale[g] | (vs.fix[src + 1] <= new[g])  # its next visit made by then
        own = sv.kind == 2
        total = np.bincount(vs.trip[own], minlength=len(sv.live))
        upto = np.bincount(
            vs.trip[own & (vs.fix <= new[w.group[sv.first_row[vs.trip]]])], minlength=len(sv.live)
        )
        total[sv.is_sa] = upto[sv.is_sa] = self.cfg.min_cells  # kept: decided before
        commit = real & final & (upto[mv.trip] >= self.cfg.min_cells)
        pending = real & ~final & (total[mv.trip] >= self.cfg.min_cells)
        # A trip is over once a kept fix after its last one is final (or its vehicle quiet).
        last_kept = np.full(len(w.start), -1, np.int64)
        at = w.kept[w.kept <= new[w.group[w.kept]]]
        np.maximum.at(last_kept, w.group[at], at)
        sg = w.group[sv.first_row]
        over = sv.live & (w.stale[sg] | (sv.last_row < last_kept[sg]))
        self.tally["trips"] += int((over & (total >= self.cfg.min_cells)).sum())
        timed = ~np.isnan(mv.traverse_s)  # a trip's first move is not in the maps
        commit &= timed
        pending &= timed
        vid = w.vid[sv.first_row[mv.trip]]
        both = self._map_moves(mv, commit | pending)
        is_commit = commit[commit | pending]
        self._update_maps(
            np.unique(w.vid),
            both.take(is_commit),
            both.take(~is_commit),
            vid[pending],
        )

    def _map_moves(self, mv: Moves, sel: np.ndarray) -> _Moves:
        """The moves ``sel`` as map keys (their day and slot by the ingest's ``day_slot``)."""
        t_enter, tr = mv.t_enter[sel], mv.traverse_s[sel]
        day, slot = day_slot(t_enter, self.cfg)
        r, c = self.grid.rows, self.grid.cols
        slot_no = slot.to_numpy(zero_copy_only=False).astype(np.int64)
        key = ((slot_no * 8 + mv.direction[sel].astype(np.int64)) * r + mv.row[sel]) * c
        key += mv.col[sel]
        day_no = day.cast(pa.int32()).to_numpy(zero_copy_only=False).astype(np.int64)
        return _Moves(day_no, key, np.rint(tr * _NS).astype(np.int64), t_enter + tr)

    def _settle(self, w: _Window, sv: _Stitched, rows: np.ndarray, new: np.ndarray) -> None:
        """Count the rows up to each new anchor, carry its visit, keep what the next needs."""
        n = len(w.vid)
        at = np.arange(n)
        settled = (at <= new[w.group]) & (at > w.old[w.group])
        reasons = w.code[settled]
        self.tally["kept"] += int((reasons < 0).sum())
        self.tally.update(REASONS[c] for c in reasons[reasons >= 0].tolist())
        moved = new > w.old
        np.maximum.at(self.frontier, w.gv[moved], w.t[new[moved]])
        self.ov_on[w.gv[moved | w.stale]] = False
        # The visit holding a new anchor inside an open trip: the last one made by then.
        ga = np.flatnonzero(moved & ~w.stale)
        seg = w.seg[new[ga]]
        ga, seg = ga[seg >= 0], seg[seg >= 0]
        if len(seg):
            ga, seg = ga[sv.live[seg]], seg[sv.live[seg]]
            vs = sv.visits
            by_then = (sv.kind > 0) & (vs.fix <= new[w.group[sv.first_row[vs.trip]]])
            last = np.full(len(sv.live), -1, np.int64)
            np.maximum.at(last, vs.trip[by_then], np.flatnonzero(by_then))
            j = last[seg]
            if (j < 0).any():
                raise AssertionError("an anchor in a trip without a visit")
            v = w.gv[ga]
            self.ov_on[v] = True
            self.ov_row[v], self.ov_col[v], self.ov_t[v] = vs.row[j], vs.col[j], vs.t_enter[j]
        # Keep the anchor and the row before it (a quiet vehicle: CONTEXT rows), and the rest.
        keep_from = np.where(moved & ~w.stale, new - 1, w.start)
        keep_from = np.where(w.stale, np.maximum(w.start, w.end - CONTEXT), keep_from)
        self.p_counted[rows[settled]] = True
        drop = rows[at < keep_from[w.group]]
        self._remember(drop)
        mask = np.zeros(len(self.p_vid), bool)
        mask[drop] = True
        self._drop(mask)

    def _remember(self, rows: np.ndarray) -> None:
        """Keep settled fixes no longer needed for matching, to tell a resent one (at least the
        last ``CONTEXT`` of each vehicle; trimmed to those when they grow past twice that)."""
        if len(rows):
            self.held.append(tuple(getattr(self, "p_" + c)[rows] for c in _HELD))
            self.n_held += len(rows)
        if self.n_held > 2 * CONTEXT * max(len(self.names), 1):
            vid, t, lon, lat = self.history()
            order = np.lexsort((t, vid))
            vid = vid[order]
            ends = np.flatnonzero(np.append(vid[1:] != vid[:-1], True))  # each one's newest
            at = np.arange(len(vid))
            newest = order[ends[np.searchsorted(ends, at)] - at < CONTEXT]
            self.held = [(vid[newest], t[newest], lon[newest], lat[newest])]
            self.n_held = len(newest)

    def history(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return the settled fixes held (vehicle, time, lon, lat) and the pending ones."""
        parts = [tuple(getattr(self, "p_" + c) for c in _HELD), *self.held]
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))  # type: ignore[return-value]

    def _candidates(self, rows: np.ndarray) -> pa.Table:
        """The rows as the ingest's candidates (``sql.candidates``' columns)."""
        n = len(rows)
        occ = self.p_occ[rows]
        return pa.table(
            {
                "fid": pa.array(np.zeros(n, np.int32)),
                "line": pa.array(self.p_seq[rows]),
                "vehicle": pa.DictionaryArray.from_arrays(
                    pa.array(self.p_vid[rows].astype(np.int32)), self._dict
                ),
                "t": pa.array(self.p_t[rows]),
                "lon": pa.array(self.p_lon[rows]),
                "lat": pa.array(self.p_lat[rows]),
                "occupied": pa.array(occ == 1, mask=occ < 0),
                "trip_key": pa.nulls(n, pa.string()),
            }
        )

    def _update_maps(
        self, vehicles: np.ndarray, commit: _Moves, pending: _Moves, pending_vid: np.ndarray
    ) -> None:
        mine = np.isin(self.provisional_vid, vehicles)  # replaced by this processing's
        self._add(_Moves.concat([self.provisional.take(mine), pending]), -1, len(pending))
        self._add(commit, 1)
        self.provisional = _Moves.concat([self.provisional.take(~mine), pending])
        self.provisional_vid = np.concatenate([self.provisional_vid[~mine], pending_vid])
        horizon = self.watermark - WINDOW_S
        self.recent = _Moves.concat([self.recent.take(self.recent.exit_t >= horizon), commit])
        self.tally["moves"] += len(commit)

    def _add(self, m: _Moves, sign: int, flip: int = 0) -> None:
        """Add ``sign`` times each move to the maps (its last ``flip`` moves the other way)."""
        if not len(m):
            return
        signs = np.full(len(m), sign, np.int64)
        if flip:
            signs[-flip:] = -sign
        for d in np.unique(m.day).tolist():
            sel = m.day == d
            if d not in self.sums:
                self.sums[d] = np.zeros(self.size, np.int64)
                self.counts[d] = np.zeros(self.size, np.int32)
            np.add.at(self.sums[d], m.key[sel], signs[sel] * m.ns[sel])
            np.add.at(self.counts[d], m.key[sel], signs[sel].astype(np.int32))

    def _drop(self, drop: np.ndarray) -> None:
        if not drop.any():
            return
        keep = ~drop
        for name in ("p_vid", "p_t", "p_lon", "p_lat", "p_occ", "p_seq", "p_counted"):
            setattr(self, name, getattr(self, name)[keep])

    # --- a snapshot of the state (RUN/live/snapshot.npz: ``cabbie.live.journal``) ------------

    _ARRAYS = (
        "p_vid", "p_t", "p_lon", "p_lat", "p_occ", "p_seq", "p_counted",
        "frontier", "last_t", "ov_on", "ov_row", "ov_col", "ov_t", "provisional_vid",
    )  # fmt: skip
    _MOVES = ("provisional", "recent")

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Return the whole state as named arrays (no objects: read back without pickle)."""
        out = {name: getattr(self, name) for name in self._ARRAYS}
        for name in self._MOVES:
            m = getattr(self, name)
            for part in ("day", "key", "ns", "exit_t"):
                out[f"{name}_{part}"] = getattr(m, part)
        for i, part in enumerate(_HELD):
            out["held_" + part] = self.history()[i][len(self.p_vid) :]
        days = sorted(self.sums)
        out["days"] = np.array(days, np.int64)
        out["sums"] = np.array([self.sums[d] for d in days], np.int64).reshape(-1, self.size)
        out["counts"] = np.array([self.counts[d] for d in days], np.int32).reshape(-1, self.size)
        out["names"] = np.array(self.names, dtype=str)
        scalars = {
            "seq": self.seq,
            "watermark": self.watermark,
            "received_at": self.received_at,
            "batches": self.batches,
            "lateness_s": self.lateness_s,
            "tally": dict(self.tally),
            "shape": list(self.shape),
        }
        out["scalars"] = np.frombuffer(json.dumps(scalars).encode(), np.uint8)
        return out

    @classmethod
    def from_arrays(cls, grid: Grid, cfg: IngestConfig, z: Any) -> LiveState:
        """Return the state that :meth:`to_arrays` wrote (``z``: a mapping of its arrays);
        LiveError if it was made for another grid or slots."""
        scalars = json.loads(bytes(z["scalars"]).decode())
        st = cls(grid, cfg, lateness_s=float(scalars["lateness_s"]))
        if tuple(scalars["shape"]) != st.shape:
            raise LiveError(f"the snapshot's maps are {scalars['shape']}, this run's {st.shape}")
        for name in cls._ARRAYS:
            setattr(st, name, np.asarray(z[name]))
        for name in cls._MOVES:
            setattr(
                st,
                name,
                _Moves(*(np.asarray(z[f"{name}_{p}"]) for p in ("day", "key", "ns", "exit_t"))),
            )
        held = tuple(np.asarray(z["held_" + part]) for part in _HELD)
        st.held, st.n_held = [held], len(held[0])
        for d, s_, c in zip(z["days"].tolist(), z["sums"], z["counts"], strict=True):
            st.sums[int(d)], st.counts[int(d)] = np.array(s_), np.array(c)
        st.names = [str(n) for n in z["names"].tolist()]
        st.vid_of = {n: i for i, n in enumerate(st.names)}
        st._dict = pa.array(st.names, pa.string())
        st.seq, st.batches = int(scalars["seq"]), int(scalars["batches"])
        st.watermark, st.received_at = float(scalars["watermark"]), float(scalars["received_at"])
        st.tally = Counter(scalars["tally"])
        return st

    # --- what the state holds --------------------------------------------------------------

    def days(self) -> list[np.datetime64]:
        """Return the local dates the maps hold moves of, in order."""
        return [EPOCH_DAY + np.timedelta64(d, "D") for d in sorted(self.sums)]

    def day_maps(self, day: Any) -> tuple[np.ndarray, np.ndarray]:
        """Return (mean seconds [slot, 8, R, C] float32, NaN: no move; count) of a local date
        (a ``datetime64`` or a ``date``)."""
        d = int((np.datetime64(day).astype("datetime64[D]") - EPOCH_DAY).astype(np.int64))
        if d not in self.sums:
            return np.full(self.shape, np.nan, np.float32), np.zeros(self.shape, np.int32)
        s, c = self.sums[d], self.counts[d]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(c > 0, s / np.maximum(c, 1) / _NS, np.nan)
        return mean.astype(np.float32).reshape(self.shape), c.reshape(self.shape).copy()

    def recent_map(self, now: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Return (mean seconds [8, R, C], count) of the moves that left their cell within
        ``WINDOW_S`` before ``now`` (default: the newest fix), open trips' included."""
        now = self.watermark if now is None else now
        m = _Moves.concat([self.recent, self.provisional])
        m = m.take((m.exit_t >= now - WINDOW_S) & (m.exit_t <= now))
        cell = m.key % (8 * self.grid.rows * self.grid.cols)
        n = 8 * self.grid.rows * self.grid.cols
        s = np.bincount(cell, weights=m.ns / _NS, minlength=n)
        c = np.bincount(cell, minlength=n)
        shape = (8, self.grid.rows, self.grid.cols)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(c > 0, s / np.maximum(c, 1), np.nan)
        return mean.reshape(shape), c.reshape(shape)

    def summary(self) -> dict[str, Any]:
        """Return the counts: received, kept, rejected by reason, pending; trips and moves."""
        rejected = {r: self.tally[r] for r in REASONS if self.tally[r]}
        pending = int((~self.p_counted).sum())
        return {
            "batches": self.batches,
            "received": self.tally["received"],
            "kept": self.tally["kept"],
            "rejected": sum(rejected.values()),
            "rejected_by_reason": rejected,
            "pending": pending,
            "trips": self.tally["trips"],
            "moves": self.tally["moves"],
            "provisional_moves": len(self.provisional),
            "vehicles": len(self.names),
        }


__all__ = ["CONTEXT", "LATE", "OUT_OF_ORDER", "REASONS", "WINDOW_S", "LiveError", "LiveState"]
