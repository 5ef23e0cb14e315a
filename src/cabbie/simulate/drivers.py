"""Trips, drivers and GPS: who goes where, how they choose their routes, what their GPS says.

- Demand: departures over the day weighted towards the peaks; homes -> business districts in the
  morning, the reverse in the evening, mixed in between; origin and destination at least 4 cells
  apart (trips of mostly 10-40 minutes).
- Drivers plan a time-dependent fastest route on the traffic they anticipate and re-plan from
  where they are whenever a new slot begins. An *experienced* driver anticipates the current map
  for the current slot and the typical pattern for the later ones (scaled by how today differs
  from it now); a *naive* driver plans on the current map only, as a navigation app on live
  traffic does. Each driver perceives each move's time with his own lognormal error
  (``perception_noise``): a random-utility choice, so near-equal routes share the drivers and
  the demonstrations are not deterministic.
- Vehicles drive on the true maps (each move's time with +-10% noise around the truth); a fleet
  of taxis serves the trips back to back, waiting (occupied = false) in between.
- GPS: a fix every ``fix_interval_s`` (+-20%), ``gps_noise_m`` of noise, dropouts, garbage.
Planning is a compiled (numba) time-dependent Dijkstra per trip; driving is vectorised over all
trips, one numpy step per cell move, never a loop per second or per fix.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from functools import partial

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from cabbie.graph import grid_graph, td_plan
from cabbie.grid import Grid, direction_of
from cabbie.maps import slot_of
from cabbie.simulate.city import City, CityConfig

_M_PER_DEG = 111_320.0
#: Origin and destination of a trip are at least this many cells apart (king moves).
MIN_TRIP_CELLS = 4


@dataclass
class DayTrips:
    """The trips of one day and the cell paths the drivers took."""

    depart: npt.NDArray[np.float64]  # seconds after local midnight
    origin: npt.NDArray[np.int64]  # node = row * cols + col
    dest: npt.NDArray[np.int64]
    naive: npt.NDArray[np.bool_]
    path_node: npt.NDArray[np.int64]  # concatenated visits of all trips
    path_t: npt.NDArray[np.float64]  # time each visit was entered (seconds after midnight)
    path_trip: npt.NDArray[np.int64]
    arrive: npt.NDArray[np.float64]
    reached: npt.NDArray[np.bool_]


def demand(
    cfg: CityConfig, city: City, rng: np.random.Generator, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (departure s after midnight, origin node, dest node) of ``n`` trips."""
    lo, hi = cfg.hours[0], cfg.hours[1] - 0.5
    grid_h = np.linspace(lo, hi, 2000)
    morning = np.exp(-(((grid_h - 8.5) / 0.8) ** 2))
    evening = np.exp(-(((grid_h - 18.0) / 0.9) ** 2))
    dens = 0.6 + 1.4 * morning + 1.2 * evening
    cdf = np.cumsum(dens) / dens.sum()
    hour = np.interp(rng.random(n), cdf, grid_h)
    w_in = np.exp(-(((hour - 8.5) / 1.2) ** 2))
    w_out = np.exp(-(((hour - 18.0) / 1.3) ** 2))
    kind = rng.random(n) * (w_in + w_out + 0.6)
    inbound, outbound = kind < w_in, (kind >= w_in) & (kind < w_in + w_out)
    home = _draw(rng, city.residential, n)
    work = _draw(rng, city.business + 0.05 * city.passable, n)
    anyw = city.passable.astype(float)
    a, b = _draw(rng, anyw, n), _draw(rng, anyw, n)
    origin = np.where(inbound, home, np.where(outbound, work, a))
    dest = np.where(inbound, work, np.where(outbound, home, b))
    far = _cells_apart(city.grid, origin, dest) >= MIN_TRIP_CELLS
    for _ in range(20):  # redraw the destinations of trips that are too short
        if far.all():
            break
        k = int((~far).sum())
        dest[~far] = _draw(rng, anyw, k)
        far = _cells_apart(city.grid, origin, dest) >= MIN_TRIP_CELLS
    keep = far
    return hour[keep] * 3600, origin[keep], dest[keep]


def _cells_apart(grid: Grid, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the number of king moves between nodes ``a`` and ``b`` on an open grid."""
    (ra, ca), (rb, cb) = grid.cell(a), grid.cell(b)
    return np.maximum(np.abs(ra - rb), np.abs(ca - cb))


def _draw(rng: np.random.Generator, weight: np.ndarray, n: int) -> np.ndarray:
    p = weight.ravel() / weight.sum()
    return rng.choice(len(p), size=n, p=p)


def anticipated_maps(
    truth: np.ndarray, pattern: np.ndarray, slot: int, *, naive: bool
) -> np.ndarray:
    """Return the maps [day, slot, dir, row, col] drivers plan on when planning in ``slot``.

    ``truth[day, slot, dir, row, col]``; ``pattern[slot, dir, row, col]``. Naive: the current
    map for all time. Experienced: the current map for the current slot, then the typical
    pattern, scaled by how today differs from it now (an incident, a rainy day), a difference
    that fades by half each slot.
    """
    now = np.where(np.isfinite(truth[:, slot]), truth[:, slot], np.inf)  # [day, dir, row, col]
    if naive:
        return np.ascontiguousarray(np.broadcast_to(now[:, None], truth.shape))
    pat = np.where(np.isfinite(pattern), pattern, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(np.isfinite(now) & np.isfinite(pat[slot]), now / pat[slot], 1.0)
    ahead = np.arange(len(pattern)) - slot
    fade = np.where(ahead > 0, 0.5 ** np.maximum(ahead, 0), 1.0)[None, :, None, None, None]
    out = pat[None] * ratio[:, None] ** fade
    out[:, slot] = now
    return out


def drive_days(
    cfg: CityConfig,
    city: City,
    truth: np.ndarray,
    pattern: np.ndarray,
    rng: np.random.Generator,
) -> list[DayTrips]:
    """Simulate every day's trips on the true maps ``truth[day, slot, dir, row, col]``.

    Every driver plans a time-dependent fastest route on the traffic he anticipates
    (:func:`anticipated_maps`) with his own perception noise, drives it on the true traffic,
    and re-plans from where he is whenever a new slot begins. All days advance together, slot by
    slot, so each planning call covers every day's active trips at once.
    """
    grid = city.grid
    n_days = truth.shape[0]
    per_day = [demand(cfg, city, rng, cfg.trips_per_day) for _ in range(n_days)]
    day = np.concatenate([np.full(len(d[0]), i) for i, d in enumerate(per_day)])
    depart, origin, dest = (np.concatenate([d[k] for d in per_day]) for k in range(3))
    n = len(depart)
    naive = rng.random(n) < cfg.naive_share
    seed = rng.integers(0, 2**62, n)  # each driver's perception of the moves
    t_first = cfg.hours[0] * 3600
    n_slots = cfg.n_slots
    node, t = origin.copy(), depart.copy()
    nodes, times, trips = [node.copy()], [t.copy()], [np.arange(n)]
    # The routes' cap; on the default city no driver's route comes near it (at most 37 moves
    # against 80), so it only guards against a plan that never arrives.
    step_cap = grid.step_cap
    steps = np.zeros(n, dtype=np.int64)
    done = node == dest
    slot_at = partial(slot_of, first_s=t_first, slot_s=cfg.slot_s, n_slots=n_slots)

    for _ in range(4 * n_slots):
        if done.all():
            break
        cur = slot_at(t)
        s = int(cur[~done].min())
        act = np.flatnonzero(~done & (cur == s))
        plans: dict[int, np.ndarray] = {}
        for kind in (False, True):
            sel = act[naive[act] == kind]
            if len(sel):
                maps = anticipated_maps(truth, pattern, s, naive=kind)
                # td_plan's numba kernel finds each move's slot with its own arithmetic on the
                # same origin and slot length (compiled code cannot call maps.slot_of).
                for i, p in zip(
                    sel,
                    td_plan(
                        grid_graph(*maps.shape[-2:]),
                        maps,
                        day[sel],
                        t_first,
                        cfg.slot_s,
                        node[sel],
                        t[sel],
                        dest[sel],
                        seed[sel],
                        cfg.perception_noise,
                    ),
                    strict=True,
                ):
                    plans[int(i)] = p
        # Drive the plans on the true traffic until the slot ends (then re-plan) or arrival.
        k = np.ones(len(act), dtype=np.int64)
        path_len = np.array([len(plans[int(i)]) for i in act])
        while True:
            go = (k < path_len) & (slot_at(t[act]) == s) & (steps[act] < step_cap)
            if not go.any():
                break
            gi = act[go]
            nxt = np.array([plans[int(i)][j] for i, j in zip(gi, k[go], strict=True)])
            (r, c), (nr, nc) = grid.cell(node[gi]), grid.cell(nxt)
            d = direction_of(nr - r, nc - c).astype(np.int64)
            tt = truth[day[gi], slot_at(t[gi]), d, r, c] * rng.lognormal(-0.005, 0.1, len(gi))
            node[gi], t[gi] = nxt, t[gi] + tt
            steps[gi] += 1
            k[go] += 1
            nodes.append(nxt)
            times.append(t[gi].copy())
            trips.append(gi)
        done[act] = (node[act] == dest[act]) | (steps[act] >= step_cap) | (path_len <= 1)
    return _split_days(
        day,
        depart,
        origin,
        dest,
        naive,
        np.concatenate(trips),
        np.concatenate(nodes),
        np.concatenate(times),
        t,
        node == dest,
    )


def _split_days(
    day: np.ndarray,
    depart: np.ndarray,
    origin: np.ndarray,
    dest: np.ndarray,
    naive: np.ndarray,
    v_trip: np.ndarray,
    v_node: np.ndarray,
    v_t: np.ndarray,
    arrive: np.ndarray,
    reached: np.ndarray,
) -> list[DayTrips]:
    """Cut the simulation of all days into one :class:`DayTrips` per day (trips from 0)."""
    order = np.lexsort((v_t, v_trip))
    v_trip, v_node, v_t = v_trip[order], v_node[order], v_t[order]
    out = []
    first = np.searchsorted(day, np.arange(day.max() + 1))
    for di in range(int(day.max()) + 1):
        sel = np.flatnonzero(day == di)
        vs = (v_trip >= sel[0]) & (v_trip <= sel[-1])
        out.append(
            DayTrips(
                depart[sel],
                origin[sel],
                dest[sel],
                naive[sel],
                v_node[vs],
                v_t[vs],
                v_trip[vs] - first[di],
                arrive[sel].copy(),
                reached[sel],
            )
        )
    return out


def gps_fixes(
    cfg: CityConfig,
    city: City,
    trips: DayTrips,
    day_epoch_local: float,
    tz_offset_s: np.ndarray,
    vehicle: np.ndarray,
    rng: np.random.Generator,
) -> pa.Table:
    """Return the GPS fixes (vehicle_id, ts, lon, lat, occupied) of one day's trips.

    The vehicle enters each cell at the recorded time through the midpoint of the edge (or
    corner) it shares with the previous cell and drives straight between such points; it starts
    at the origin's centre and stops at the destination's centre half a traverse after entering.
    ``tz_offset_s``: local - UTC per trip.
    """
    grid = city.grid
    pr, pc = grid.cell(trips.path_node)
    lon_c, lat_c = grid.cell_center(pr, pc)
    first = np.concatenate(([True], trips.path_trip[1:] != trips.path_trip[:-1]))
    last = np.concatenate((trips.path_trip[1:] != trips.path_trip[:-1], [True]))
    prev = np.maximum(np.arange(len(pr)) - 1, 0)
    # Entry point: midway between this cell's centre and the previous one's (the shared edge).
    lon_p = np.where(first, lon_c, (lon_c + lon_c[prev]) / 2)
    lat_p = np.where(first, lat_c, (lat_c + lat_c[prev]) / 2)
    t_p = trips.path_t.copy()
    # Append the stop at the destination's centre, about half a traverse after entering it.
    dwell = 60.0 + 30 * rng.random(int(last.sum()))
    idx_last = np.flatnonzero(last)
    ins = idx_last + 1
    lon_w = np.insert(lon_p, ins, lon_c[idx_last])
    lat_w = np.insert(lat_p, ins, lat_c[idx_last])
    t_w = np.insert(t_p, ins, t_p[idx_last] + dwell)
    trip_w = np.insert(trips.path_trip, ins, trips.path_trip[idx_last])

    # Sample times: every interval (+-20%) from departure to arrival, per trip.
    start = trips.depart
    end = t_w[np.flatnonzero(np.r_[trip_w[1:] != trip_w[:-1], True])]
    n_fix = np.maximum(((end - start) / cfg.fix_interval_s).astype(np.int64) + 1, 1)
    ftrip = np.repeat(np.arange(len(start)), n_fix)
    k = np.arange(len(ftrip)) - np.repeat(np.cumsum(n_fix) - n_fix, n_fix)
    ft = (
        start[ftrip]
        + k * cfg.fix_interval_s
        + rng.uniform(-0.2, 0.2, len(ftrip)) * cfg.fix_interval_s
    )
    ft = np.clip(ft, start[ftrip], end[ftrip])
    # Interpolate within each trip: make time globally increasing by trip blocks.
    span = float(np.max(end - start)) + 10 * cfg.fix_interval_s + 1.0
    key_w = trip_w * span * 4 + (t_w - start[trip_w])
    key_f = ftrip * span * 4 + (ft - start[ftrip])
    flon = np.interp(key_f, key_w, lon_w)
    flat = np.interp(key_f, key_w, lat_w)
    occupied = np.ones(len(ft), dtype=bool)
    # Waiting after the trip, empty: two fixes at the destination.
    wait_trip = np.repeat(np.arange(len(start)), 2)
    wt = end[wait_trip] + np.tile([cfg.fix_interval_s, 2 * cfg.fix_interval_s], len(start))
    wlon, wlat = grid.cell_center(*grid.cell(trips.dest[wait_trip]))
    ftrip = np.concatenate([ftrip, wait_trip])
    ft = np.concatenate([ft, wt])
    flon, flat = np.concatenate([flon, wlon]), np.concatenate([flat, wlat])
    occupied = np.concatenate([occupied, np.zeros(len(wt), dtype=bool)])

    lat0 = np.radians((grid.min_lat + grid.max_lat) / 2)
    flon = flon + rng.normal(0, cfg.gps_noise_m, len(ft)) / (_M_PER_DEG * np.cos(lat0))
    flat = flat + rng.normal(0, cfg.gps_noise_m, len(ft)) / _M_PER_DEG
    u = rng.random(len(ft))
    keep = u >= cfg.dropout
    zero = u < cfg.garbage / 2
    jump = (u >= cfg.garbage / 2) & (u < cfg.garbage)
    flon = np.where(zero, 0.0, np.where(jump, flon + 0.08, flon))
    flat = np.where(zero, 0.0, flat)
    keep |= zero | jump
    ts_utc = day_epoch_local + ft - tz_offset_s[ftrip]
    sel = np.flatnonzero(keep)
    return pa.table(
        {
            "vehicle_id": pa.array(vehicle[ftrip[sel]], pa.int64()),
            "ts": pa.array(
                np.round(ts_utc[sel] * 1000).astype(np.int64), pa.timestamp("ms", tz="UTC")
            ),
            "lon": flon[sel],
            "lat": flat[sel],
            "occupied": occupied[sel],
        }
    )


def assign_vehicles(depart: np.ndarray, end: np.ndarray, fleet: int) -> np.ndarray:
    """Return a vehicle number per trip so that no vehicle serves two trips at once.

    Greedy: trips by departure, each to the vehicle free earliest (a loop over trips, not fixes).
    """
    order = np.argsort(depart, kind="stable")
    free: list[tuple[float, int]] = [(-np.inf, v) for v in range(fleet)]
    heapq.heapify(free)
    out = np.empty(len(depart), dtype=np.int64)
    next_v = fleet
    for i in order:
        at, v = free[0]
        if at <= depart[i]:
            heapq.heapreplace(free, (float(end[i]) + 180.0, v))
        else:  # every vehicle busy: a new one joins
            v = next_v
            next_v += 1
            heapq.heappush(free, (float(end[i]) + 180.0, v))
        out[i] = v
    return out
