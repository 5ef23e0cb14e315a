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
   ``ingest.batch.process_vehicles``, the function the batch ingest calls: its pending fixes
   and ``CONTEXT`` settled fixes before them, sorted by (vehicle, time, arrival) as the ingest
   sorts by (vehicle, time, file, line).

A trip is final once ``CONTEXT`` fixes of its vehicle follow it (the cleaning of a fix looks at
a few neighbours: spikes, bursts of up to 3) or its vehicle has been quiet for longer than
``--gap`` (any later fix starts a new trip). A final trip's moves are committed to the maps;
the moves of the trips still open are in the maps provisionally (replaced each time their
vehicle is processed again), so a fix reaches the maps in the batch that brings it. A fix is
counted (kept, or rejected with its reason) when it settles: every fix before its vehicle's
first open trip with ``CONTEXT`` fixes after it. ``received == kept + rejected + pending``.

The maps hold, per local day and slot, the sum (integer nanoseconds: adding and removing
provisional moves is exact) and the count of the traverse times of the moves that entered a
cell in that slot: their mean is the batch ingest's ``ttm`` (``--ttm-stat mean``). The "last 5
minutes" map holds the moves that left their cell within ``WINDOW_S`` of the newest fix.

The state is a function of the batches applied, in order (no wall clock: the receipt time is
part of the batch), so the journal of batches rebuilds it exactly (:mod:`cabbie.live.journal`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.ingest import schema
from cabbie.ingest.batch import process_vehicles, window_codes
from cabbie.ingest.byvehicle import FileRows, sql_reasons
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.readers import Source
from cabbie.live.fixes import FixBatch
from cabbie.maps import EPOCH_DAY
from cabbie.timezone import utc_offsets

#: Settled fixes kept before a vehicle's pending ones, and fixes that must follow a trip before
#: it is final: the ingest's cleaning of a fix reads a few neighbours (spikes in rounds, bursts
#: of up to 3 garbage fixes), so 16 leave it the same as over the whole day.
CONTEXT = 16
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
_FILES = pa.array(["live"], pa.string())
_NS = 1e9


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
        new = False
        for i in np.flatnonzero(alive).tolist():
            name = vehicle[i]
            v = self.vid_of.get(name)
            if v is None:
                v = self.vid_of[name] = len(self.names)
                self.names.append(name)
                new = True
            vid[i] = v
        if new:
            grow = len(self.names) - len(self.frontier)
            self.frontier = np.append(self.frontier, np.full(grow, -np.inf))
            self.last_t = np.append(self.last_t, np.full(grow, -np.inf))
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
        for i in behind.tolist():  # rare: a resent or reordered fix
            v, ti = int(vid[i]), float(b.t[i])
            mine = np.flatnonzero((self.p_vid == v) & (self.p_t == ti))
            if not len(mine):
                code[i] = _CODE[OUT_OF_ORDER]
            elif ((self.p_lon[mine] == b.lon[i]) & (self.p_lat[mine] == b.lat[i])).any():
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
        self._process(np.unique(self.p_vid[~self.p_counted]), flush=True)

    # --- cleaning, trips and moves of the touched vehicles -----------------------------------

    def _process(self, touched: np.ndarray, *, flush: bool = False) -> None:
        quiet = np.flatnonzero(self.last_t < self.watermark - self.cfg.gap_s)
        if len(quiet):  # vehicles gone quiet with fixes still pending: their trips are over
            waiting = np.unique(self.p_vid[~self.p_counted])
            touched = np.union1d(touched, np.intersect1d(quiet, waiting))
        if not len(touched):
            return
        rows = np.flatnonzero(np.isin(self.p_vid, touched))
        rows = rows[np.lexsort((self.p_seq[rows], self.p_t[rows], self.p_vid[rows]))]
        vid, t = self.p_vid[rows], self.p_t[rows]
        counted = self.p_counted[rows]
        res = process_vehicles(self._candidates(rows), _SOURCE, self.grid, self.cfg, _FILES, 0)
        code, seg, trip = self._classified(res, self.p_seq[rows])
        start = np.flatnonzero(np.diff(vid, prepend=-1))  # each vehicle's first row
        end = np.append(start[1:], len(vid))
        group = np.cumsum(np.diff(vid, prepend=-1) != 0) - 1  # row -> vehicle group
        stale = flush | (t[end - 1] < self.watermark - self.cfg.gap_s)  # per group

        # Segments (trips before the min-cells rule): first and last row, live (its first
        # fix not yet counted), final.
        in_seg = np.flatnonzero(seg >= 0)
        ids, first = np.unique(seg[in_seg], return_index=True)
        last = np.zeros(len(ids), np.int64)
        np.maximum.at(last, np.searchsorted(ids, seg[in_seg]), in_seg)
        first = in_seg[first]
        g = group[first]
        live = ~counted[first]
        final = live & ((end[g] - last - 1 >= CONTEXT) | stale[g])
        # Settle point per vehicle: its first open segment's first row, CONTEXT rows before
        # its end.
        settle = np.where(stale, end, np.maximum(start, end - CONTEXT))
        open_trips = live & ~final
        np.minimum.at(settle, g[open_trips], first[open_trips])

        settled = (np.arange(len(vid)) < settle[group]) & ~counted
        reasons = code[settled]
        self.tally["kept"] += int((reasons < 0).sum())
        self.tally.update(REASONS[c] for c in reasons[reasons >= 0].tolist())
        moves, move_trip = self._moves(res)
        kept_seg = np.zeros(res.n_trips, np.int64)  # kept trip id -> its segment
        kept_seg[trip[trip >= 0]] = seg[trip >= 0]
        owner = np.searchsorted(ids, kept_seg[move_trip])
        self.tally["trips"] += int(final[np.searchsorted(ids, kept_seg)].sum())
        commit = moves.take(final[owner])
        pending = moves.take(open_trips[owner])
        pending_vid = vid[first[owner]][open_trips[owner]]
        self._update_maps(np.unique(vid), commit, pending, pending_vid)

        # Keep CONTEXT settled rows before each vehicle's settle point; drop the rest.
        has = settle > start
        np.maximum.at(self.frontier, vid[start[has]], t[settle[has] - 1])
        keep_from = np.maximum(start, settle - CONTEXT)
        drop = np.zeros(len(self.p_vid), bool)
        drop[rows[np.arange(len(vid)) < keep_from[group]]] = True
        self.p_counted[rows[settled]] = True
        self._drop(drop)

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

    @staticmethod
    def _classified(res: Any, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per candidate row: its reject code (-1 kept), segment and kept trip (-1: none)."""
        rej = res.rejects
        is_rej = np.isin(seq, rej.column("line").to_numpy())
        code = np.full(len(seq), -1, np.int64)
        code[is_rej] = rej.column("reason").combine_chunks().indices.to_numpy()
        trip = np.full(len(seq), -1, np.int64)
        trip[~is_rej] = pc.fill_null(res.points.column("trip_id"), -1).to_numpy()
        seg = np.full(len(seq), -1, np.int64)
        seg[~is_rej] = res.segment
        return code, seg, trip

    def _moves(self, res: Any) -> tuple[_Moves, np.ndarray]:
        """The batch's moves with a traverse time as map keys, and the trip of each."""
        mv = res.moves
        tr = pc.fill_null(mv.column("traverse_s").cast(pa.float64()), np.nan).to_numpy()
        ok = ~np.isnan(tr)
        cols = {
            c: mv.column(c).to_numpy(zero_copy_only=False)[ok]
            for c in ("trip_id", "slot", "direction", "row", "col")
        }
        day = mv.column("day").cast(pa.int32()).to_numpy(zero_copy_only=False)[ok]
        t_enter = mv.column("t_enter").cast(pa.int64()).to_numpy(zero_copy_only=False)[ok] / 1e3
        r, c = self.grid.rows, self.grid.cols
        key = (
            (cols["slot"].astype(np.int64) * 8 + cols["direction"].astype(np.int64)) * r
            + cols["row"].astype(np.int64)
        ) * c + cols["col"].astype(np.int64)
        tr = tr[ok]
        m = _Moves(day.astype(np.int64), key, np.rint(tr * _NS).astype(np.int64), t_enter + tr)
        return m, cols["trip_id"].astype(np.int64)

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
