"""The live edge maps of a road run: fleet fixes in, edge traverse times out, by the batch's
own rules (``cabbie ingest``'s cleaning and trips, ``cabbie match``'s matcher, the edge-map
rule of :mod:`cabbie.roads.edgemaps`).

:class:`LiveRoads` wraps the grid's :class:`cabbie.live.state.LiveState`, which cleans the
fixes and splits them into trips batch by batch exactly as the batch ingest does, and watches
each window it processes (``LiveState.on_window``):

- A trip **completes** when the grid state counts it (a final kept fix follows it, or its
  vehicle has been quiet for longer than ``--gap``; every one at ``flush``). Its kept fixes,
  in time order and with their times at the milliseconds points.parquet stores, are matched
  once by the run's :class:`cabbie.roads.matching.Matcher` with the match stage's settings
  (RUN/roads/match/stage.json): the call ``cabbie match`` makes for that trip. Its traversals
  (times at traversals.parquet's milliseconds) go into the edge maps for good.
- The fixes of an open trip that are final (up to its vehicle's anchor) are kept per vehicle;
  an open trip with ``min_cells`` visits (the grid state's provisional trips) is **matched
  provisionally**, all its fixes so far, when the maps are next read, and its traversals stand
  in the maps until its vehicle is processed again: a fix reaches the edge maps in the batch
  that brings it. HMM matching decodes a trip as a whole (a later fix can change the edges of
  earlier ones), so an open trip's edges are never committed piecemeal.

The maps hold, per local day (any day, not only the run's) and slot of the run's axes
(RUN/ttm.npz), the sum and count of the edge times of the traversals that entered an edge in
that slot (``edgemaps.timed`` and ``edge_seconds``: at least half the edge driven, the part
driven scaled to the whole edge); their mean is ``cabbie match``'s etm.npz entry. The "last 5
minutes" map holds the traversals (completed and provisional) that left their edge within
``WINDOW_S`` of the newest fix.

What a route may know on a day that is not one of the run's (:func:`road_history`,
:func:`forecast_edges`; the blend itself is ``knowledge.live_current``'s rule, on edges):
history is the run's edge maps averaged over its days of that weekday, filled as every road
router sees them (``maps.fill_edge_blanks``); live values replace it, and fade into it over
the hour ahead, where the fleet drove the edge; the run's edge forecasters predict the slots
ahead from the run's edge maps followed by the live day's.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cabbie.forecast.models import Forecaster
from cabbie.grid import Grid
from cabbie.ingest.config import IngestConfig
from cabbie.known import FORECAST_FLOOR_S
from cabbie.live.knowledge import weekday_mean
from cabbie.live.state import WINDOW_S, LiveError, LiveState
from cabbie.maps import EPOCH_DAY, fill_edge_blanks
from cabbie.roads.edgemaps import EdgeMaps, edge_seconds, local_day_slot, timed
from cabbie.roads.job import stored_ms
from cabbie.roads.matching import MATCHED, STATUSES, MatchConfig, Matcher, Traversals
from cabbie.roads.network import RoadNetwork
from cabbie.run import Run, RunError

FloatArray = npt.NDArray[np.float64]
#: A trip's fixes: (t UTC s at the milliseconds stored, lon, lat), in time order.
Fixes = tuple[FloatArray, FloatArray, FloatArray]
_TRAV = ("edge", "t_enter", "t_exit", "share")


@dataclass
class _Trav:
    """Traversals as the edge maps read them (times at traversals.parquet's milliseconds)."""

    edge: npt.NDArray[np.int64]
    t_enter: FloatArray
    t_exit: FloatArray
    share: FloatArray

    @staticmethod
    def of(tr: Traversals) -> _Trav:
        return _Trav(
            tr.edge.astype(np.int64),
            stored_ms(tr.t_enter) / 1000.0,
            stored_ms(tr.t_exit) / 1000.0,
            tr.share.astype(np.float64),
        )

    @staticmethod
    def concat(parts: list[_Trav]) -> _Trav:
        if not parts:
            z = np.zeros(0)
            return _Trav(np.zeros(0, np.int64), z, z, z)
        return _Trav(*(np.concatenate([getattr(p, k) for p in parts]) for k in _TRAV))

    def take(self, mask: npt.NDArray[np.bool_]) -> _Trav:
        return _Trav(*(getattr(self, k)[mask] for k in _TRAV))

    def __len__(self) -> int:
        return len(self.edge)


def match_settings(run: Run) -> MatchConfig:
    """Return the settings RUN's trips were matched with (RunError if they were not)."""
    match = run.read_manifest().get("roads", {}).get("match", {})
    if "settings" not in match or not run.etm.exists():
        raise RunError(f"{run.root} has no matched trips: run `cabbie match --run {run.root}`")
    return MatchConfig(**match["settings"])


class LiveRoads:
    """The live state of a road run: the grid's live state, and edge maps per day and slot."""

    def __init__(
        self,
        grid: Grid,
        cfg: IngestConfig,
        matcher: Matcher,
        axes: EdgeMaps,
        *,
        state: LiveState | None = None,
    ) -> None:
        if len(axes.edge_id) != matcher.net.n_edges:
            raise LiveError(
                f"the edge maps have {len(axes.edge_id)} edges, the network {matcher.net.n_edges}"
            )
        self.state = state or LiveState(grid, cfg)
        self.state.on_window = self._observe
        self.cfg, self.matcher = cfg, matcher
        self.slot_start, self.slot_s, self.tz = axes.slot_start, float(axes.slot_s), axes.tz
        self.n_slots, self.n_edges = len(axes.slot_start), matcher.net.n_edges
        self.size = self.n_slots * self.n_edges
        self.open: dict[int, Fixes] = {}  # per vehicle: the final fixes of its open trip
        self.prov: dict[int, list[Fixes]] = {}  # per vehicle: its open trips with min_cells
        self.prov_trav: dict[int, _Trav] = {}  # their traversals, matched when read
        self.dirty: set[int] = set()  # vehicles whose open trips changed since
        self.sums: dict[int, FloatArray] = {}  # day number -> [slot * edge] seconds
        self.counts: dict[int, npt.NDArray[np.int64]] = {}
        self.recent = _Trav.concat([])  # completed trips' traversals that left lately
        self.tally: Counter[str] = Counter()
        self.match_cpu_s = 0.0

    @classmethod
    def for_run(cls, run: Run, net: RoadNetwork, grid: Grid, z: Any | None = None) -> LiveRoads:
        """Return the live road state of RUN (``z``: a snapshot's arrays to resume from);
        RunError if RUN's trips were never matched, LiveError for a snapshot of another run."""
        cfg = IngestConfig.from_dict(run.read_manifest()["config"])
        mcfg = match_settings(run)
        axes = EdgeMaps.load(run.etm)
        matcher = Matcher(net, mcfg, run.match_dir / "ubodt")
        if z is None:
            return cls(grid, cfg, matcher, axes)
        return cls.from_arrays(grid, cfg, matcher, axes, z)

    # --- what the grid state hands over ---------------------------------------------------

    @property
    def watermark(self) -> float:
        return self.state.watermark

    @property
    def batches(self) -> int:
        return self.state.batches

    def apply(self, batch: Any, received_at: float) -> dict[str, Any]:
        """Apply one batch (``LiveState.apply``); completed trips are matched as it goes."""
        return self.state.apply(batch, received_at)

    def flush(self) -> None:
        """Settle every pending fix and trip (the end of the input): every trip completes."""
        self.state.flush()

    def _observe(self, w: Any, sv: Any, rows: np.ndarray, new: np.ndarray) -> None:
        """Follow one processed window of the grid state (``LiveState._process``): match the
        trips it counts, keep the final fixes of the open trips, note the provisional ones."""
        st, min_cells = self.state, self.cfg.min_cells
        n_groups = len(w.start)
        nseg = len(sv.live)
        t = stored_ms(w.t) / 1000.0  # as points.parquet stores them
        lon, lat = st.p_lon[rows], st.p_lat[rows]
        # The grid state's own tests (``_moves_and_trips``): a segment's visits, and whether
        # it is over (a final kept fix after its last one, or its vehicle quiet).
        vs = sv.visits
        total = np.bincount(vs.trip[sv.kind == 2], minlength=nseg)
        total[sv.is_sa] = min_cells
        last_kept = np.full(n_groups, -1, np.int64)
        at = w.kept[w.kept <= new[w.group[w.kept]]]
        np.maximum.at(last_kept, w.group[at], at)
        sg = w.group[sv.first_row] if nseg else np.zeros(0, np.int64)
        over = sv.live & (w.stale[sg] | (sv.last_row < last_kept[sg]))
        moved = new > w.old
        anchor_seg = np.full(n_groups, -1, np.int64)
        ok = moved & ~w.stale & (new >= w.start)
        anchor_seg[ok] = w.seg[new[ok]]
        in_seg = np.flatnonzero(w.seg >= 0)
        order = in_seg[np.argsort(w.seg[in_seg], kind="stable")]
        cuts = np.searchsorted(w.seg[order], np.arange(nseg + 1))
        done: list[Fixes] = []
        opened: dict[int, Fixes] = {}
        prov: dict[int, list[Fixes]] = {}
        for s in np.flatnonzero(sv.live).tolist():
            g = int(sg[s])
            v = int(w.gv[g])
            r = order[cuts[s] : cuts[s + 1]]
            fresh = r[r > w.old[g]]
            prefix = self.open.get(v) if sv.is_sa[s] else None
            if sv.is_sa[s] and prefix is None:
                raise AssertionError("an open trip without its fixes")
            whole = _join(prefix, (t[fresh], lon[fresh], lat[fresh]))
            if over[s]:
                if total[s] >= min_cells:
                    done.append(whole)
                continue
            if total[s] >= min_cells:
                prov.setdefault(v, []).append(whole)
            if anchor_seg[g] == s:
                final = fresh[fresh <= new[g]]
                opened[v] = _join(prefix, (t[final], lon[final], lat[final]))
        for g in range(n_groups):
            v = int(w.gv[g])
            if w.stale[g] or moved[g]:
                if v in opened:
                    self.open[v] = opened[v]
                else:
                    self.open.pop(v, None)
            if v in prov:
                self.prov[v] = prov[v]
            else:
                self.prov.pop(v, None)
            self.prov_trav.pop(v, None)
            self.dirty.add(v)
        if done:
            self._commit(self._match(done, "trips"))
        horizon = st.watermark - WINDOW_S
        self.recent = self.recent.take(self.recent.t_exit >= horizon)

    def _match(self, trips: list[Fixes], what: str) -> _Trav:
        """Return the traversals of ``trips`` as ``cabbie match`` makes them (one trip at a
        time: ``Matcher.match``), counting their statuses under ``what``."""
        c = time.process_time()
        parts = []
        for tt, lo, la in trips:
            x, y = self.matcher.project(lo, la)
            status, n_matched, tr = self.matcher.match(x, y, tt)
            if what == "trips":
                self.tally[status] += 1
                self.tally["fixes"] += len(tt)
                self.tally["fixes_matched"] += n_matched
            if status == MATCHED and len(tr.edge):
                parts.append(_Trav.of(tr))
        self.match_cpu_s += time.process_time() - c
        out = _Trav.concat(parts)
        if what == "trips":
            self.tally["traversals"] += len(out)
        return out

    def _keys(self, tr: _Trav) -> tuple[np.ndarray, np.ndarray, FloatArray]:
        """Return (day number, flat (slot, edge), edge seconds) of the traversals that count."""
        day, slot, hours = local_day_slot(tr.t_enter, self.tz, self.slot_start, self.slot_s)
        ok = hours & timed(tr.t_enter, tr.t_exit, tr.share)
        sec = edge_seconds(tr.t_enter[ok], tr.t_exit[ok], tr.share[ok])
        return day[ok], slot[ok] * self.n_edges + tr.edge[ok], sec

    def _commit(self, tr: _Trav) -> None:
        day, key, sec = self._keys(tr)
        for d in np.unique(day).tolist():
            sel = day == d
            if d not in self.sums:
                self.sums[d] = np.zeros(self.size)
                self.counts[d] = np.zeros(self.size, np.int64)
            np.add.at(self.sums[d], key[sel], sec[sel])
            np.add.at(self.counts[d], key[sel], 1)
        self.recent = _Trav.concat([self.recent, tr])

    def provisional(self) -> _Trav:
        """Return the open trips' traversals (matched now where their fixes changed)."""
        for v in sorted(self.dirty):
            if v in self.prov:
                self.prov_trav[v] = self._match(self.prov[v], "open")
        self.dirty.clear()
        return _Trav.concat([self.prov_trav[v] for v in sorted(self.prov_trav)])

    # --- the maps ----------------------------------------------------------------------------

    def days(self) -> list[np.datetime64]:
        """Return the local dates the edge maps hold traversals of (completed or open)."""
        day, _, _ = self._keys(self.provisional())
        have = set(self.sums) | set(np.unique(day).tolist())
        return [EPOCH_DAY + np.timedelta64(d, "D") for d in sorted(have)]

    def day_maps(self, day: Any) -> tuple[np.ndarray, np.ndarray]:
        """Return (mean seconds [slot, edge] float32, NaN: no traversal; count) of a local
        date, open trips' provisional traversals included."""
        d = int((np.datetime64(day).astype("datetime64[D]") - EPOCH_DAY).astype(np.int64))
        s = self.sums.get(d, np.zeros(self.size)).copy()
        c = self.counts.get(d, np.zeros(self.size, np.int64)).copy()
        pday, key, sec = self._keys(self.provisional())
        mine = pday == d
        np.add.at(s, key[mine], sec[mine])
        np.add.at(c, key[mine], 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(c > 0, s / np.maximum(c, 1), np.nan)
        shape = (self.n_slots, self.n_edges)
        return mean.astype(np.float32).reshape(shape), c.reshape(shape)

    def recent_map(self, now: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Return (mean seconds [edge], count) of the traversals that left their edge within
        ``WINDOW_S`` before ``now`` (default: the newest fix), open trips' included."""
        now = self.watermark if now is None else now
        tr = _Trav.concat([self.recent, self.provisional()])
        ok = timed(tr.t_enter, tr.t_exit, tr.share) & (tr.t_exit >= now - WINDOW_S)
        ok &= tr.t_exit <= now
        sec = edge_seconds(tr.t_enter[ok], tr.t_exit[ok], tr.share[ok])
        s = np.bincount(tr.edge[ok], weights=sec, minlength=self.n_edges)
        c = np.bincount(tr.edge[ok], minlength=self.n_edges)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(c > 0, s / np.maximum(c, 1), np.nan), c

    def summary(self) -> dict[str, Any]:
        """Return the grid state's counts and, under ``roads``, the matching's."""
        out = self.state.summary()
        out["roads"] = {
            "trips_matched": self.tally[MATCHED],
            "trips_by_status": {s: self.tally[s] for s in STATUSES},
            "fixes_in_trips": self.tally["fixes"],
            "fixes_matched": self.tally["fixes_matched"],
            "traversals": self.tally["traversals"],
            "open_trips": sum(len(p) for p in self.prov.values()),
            "edges": self.n_edges,
        }
        return out

    # --- a snapshot (with the grid state's arrays; no objects, read back without pickle) ------

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Return the whole state as named arrays: the grid state's and ``roads_*``."""
        out = self.state.to_arrays()
        out.update(_flat("roads_open", {v: [f] for v, f in self.open.items()}))
        out.update(_flat("roads_prov", self.prov))
        days = sorted(self.sums)
        out["roads_days"] = np.array(days, np.int64)
        out["roads_sums"] = np.array([self.sums[d] for d in days]).reshape(-1, self.size)
        out["roads_counts"] = np.array([self.counts[d] for d in days], np.int64).reshape(
            -1, self.size
        )
        for k in _TRAV:
            out["roads_recent_" + k] = getattr(self.recent, k)
        scalars = {
            "tally": dict(self.tally),
            "match": self.matcher.cfg.to_dict(),
            "edges": self.n_edges,
            "slots": self.n_slots,
        }
        out["roads_scalars"] = np.frombuffer(json.dumps(scalars).encode(), np.uint8)
        return out

    @classmethod
    def from_arrays(
        cls, grid: Grid, cfg: IngestConfig, matcher: Matcher, axes: EdgeMaps, z: Any
    ) -> LiveRoads:
        """Return the state :meth:`to_arrays` wrote; LiveError if it was made for other
        edges, slots or match settings (or by the grid's live service)."""
        if "roads_scalars" not in z:
            raise LiveError("the live snapshot holds no edge maps: it is a grid service's")
        sc = json.loads(bytes(z["roads_scalars"]).decode())
        if sc["edges"] != matcher.net.n_edges or sc["slots"] != len(axes.slot_start):
            raise LiveError(
                f"the snapshot's edge maps are {sc['slots']} slots x {sc['edges']} edges, this "
                f"run's {len(axes.slot_start)} x {matcher.net.n_edges}"
            )
        if sc["match"] != matcher.cfg.to_dict():
            raise LiveError("the snapshot was matched with other settings than RUN/roads/match")
        out = cls(grid, cfg, matcher, axes, state=LiveState.from_arrays(grid, cfg, z))
        out.open = {v: fs[0] for v, fs in _unflat("roads_open", z).items()}
        out.prov = _unflat("roads_prov", z)
        out.dirty = set(out.prov)
        days, sums, counts = z["roads_days"].tolist(), z["roads_sums"], z["roads_counts"]
        for d, s, c in zip(days, sums, counts, strict=True):
            out.sums[int(d)], out.counts[int(d)] = np.array(s), np.array(c)
        out.recent = _Trav(*(np.asarray(z["roads_recent_" + k]) for k in _TRAV))
        out.tally = Counter(sc["tally"])
        return out


def _join(a: Fixes | None, b: Fixes) -> Fixes:
    if a is None:
        return b
    return tuple(np.concatenate([x, y]) for x, y in zip(a, b, strict=True))  # type: ignore[return-value]


def _flat(name: str, trips: dict[int, list[Fixes]]) -> dict[str, np.ndarray]:
    """Return per-vehicle lists of trips as flat arrays (vehicle, trip, t, lon, lat per fix)."""
    vid, no, parts = [], [], []
    for v in sorted(trips):
        for i, f in enumerate(trips[v]):
            vid.append(np.full(len(f[0]), v, np.int64))
            no.append(np.full(len(f[0]), i, np.int64))
            parts.append(f)
    cat = (lambda xs: np.concatenate(xs)) if parts else (lambda xs: np.zeros(0))
    return {
        f"{name}_vid": cat(vid).astype(np.int64),
        f"{name}_trip": cat(no).astype(np.int64),
        f"{name}_t": cat([p[0] for p in parts]),
        f"{name}_lon": cat([p[1] for p in parts]),
        f"{name}_lat": cat([p[2] for p in parts]),
    }


def _unflat(name: str, z: Any) -> dict[int, list[Fixes]]:
    vid, no = np.asarray(z[f"{name}_vid"]), np.asarray(z[f"{name}_trip"])
    t, lon, lat = (np.asarray(z[f"{name}_{k}"]) for k in ("t", "lon", "lat"))
    out: dict[int, list[Fixes]] = {}
    if not len(vid):
        return out
    cut = np.flatnonzero(np.r_[True, (vid[1:] != vid[:-1]) | (no[1:] != no[:-1]), True])
    for a, b in zip(cut[:-1].tolist(), cut[1:].tolist(), strict=True):
        out.setdefault(int(vid[a]), []).append((t[a:b], lon[a:b], lat[a:b]))
    return out


# --- what a route may know on a live (or any other) day --------------------------------------


def road_history(etm: EdgeMaps, fit_days: np.ndarray, free_s: np.ndarray, weekday: int) -> Any:
    """Return (H [slot, edge] filled seconds, the run days it averages) of a weekday (Monday
    0): the mean of the run's edge maps over its days of that weekday (over all its days where
    those have none), filled as every road router sees the run's maps (``fill_edge_blanks``
    with the run's fitting days)."""
    h, n_days = weekday_mean(etm.day, etm.etm, weekday)
    fit = np.asarray(fit_days)
    stacked = np.concatenate([etm.etm[fit], h[np.newaxis].astype(np.float32)])
    return fill_edge_blanks(stacked, np.arange(len(fit)), free_s)[-1], n_days


def forecast_edges(
    model: Forecaster, etm: np.ndarray, day_maps: np.ndarray, now_slot: int
) -> FloatArray:
    """Return an edge forecaster's prediction [slot, edge] of the live day from the run's edge
    maps followed by the day's live maps up to ``now_slot`` (later slots NaN: not seen yet),
    floored as the offline routers read a forecast (``known.FORECAST_FLOOR_S``)."""
    live = np.full(etm.shape[1:], np.nan, np.float32)
    live[: now_slot + 1] = day_maps[: now_slot + 1]
    pred = np.asarray(model.predict(np.concatenate([etm, live[None]]), [len(etm)])[0])
    return np.maximum(pred.astype(np.float64), FORECAST_FLOOR_S)


__all__ = ["LiveRoads", "forecast_edges", "match_settings", "road_history"]
