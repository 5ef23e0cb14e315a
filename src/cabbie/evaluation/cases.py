"""Test cases: the recorded trips of the test days (or test taxis), with the driver's route.

``Cases.queries`` is what the routers see of them (``routing.routers.Queries``): origin,
destination and departure; the recorded duration and route are the scorer's.

On the built-in city, ``true_routes`` reads each test trip's true driven path off
RUN/truth/paths.parquet: the simulated trip is the one of the same vehicle that departed last
at or before the GPS trip's first fix (and had not arrived yet); its path is cut from the first
visit of the trip's origin cell to the next visit of its destination cell. A trip with no such
simulated trip, or whose origin or destination cell is not on that path (a GPS fix drawn into
a neighbouring cell), has no true path (an empty route).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.grid import DIRECTION_OFFSETS, Grid
from cabbie.maps import TrafficMaps
from cabbie.routing.routers import Queries
from cabbie.run import Run, read_parquet
from cabbie.timezone import seconds_of_day

#: The command that writes RUN/truth (the simulator's own files).
SIMULATE = "cabbie simulate city"


@dataclass
class Cases:
    """One row per test trip: where and when it starts, where it ends, how long it took."""

    trip_id: np.ndarray
    vehicle: np.ndarray
    start: np.ndarray  # departure (first fix), ms since the epoch, UTC
    day: np.ndarray  # position on the maps' day axis
    slot: np.ndarray  # departure slot
    t0: np.ndarray  # departure, seconds after local midnight
    origin: np.ndarray  # node
    dest: np.ndarray  # node
    real_s: np.ndarray  # the recorded duration (first to last fix of the trip)
    driver: list[np.ndarray]  # the recorded route: node sequence origin .. dest
    peak: np.ndarray  # departs in a peak slot

    def __len__(self) -> int:
        return len(self.origin)

    @property
    def queries(self) -> Queries:
        """Return what a router is asked: origin, destination and departure of each case."""
        return Queries(self.origin, self.dest, self.day, self.slot, self.t0)

    def take(self, idx: np.ndarray) -> Cases:
        """Return the cases at positions ``idx``."""
        fields: dict[str, Any] = {
            k: ([v[i] for i in idx] if isinstance(v, list) else v[idx])
            for k, v in self.__dict__.items()
        }
        return Cases(**fields)


def load_cases(
    run: Run,
    maps: TrafficMaps,
    trip_role: np.ndarray,
    *,
    role: str = "test",
    max_cases: int | None = None,
    seed: int = 0,
) -> Cases:
    """Return the ``role`` trips of RUN (origin differs from destination) as test cases.

    ``trip_role``: per row of trips.parquet. At most ``max_cases``, drawn at random (``seed``).
    """
    trips = read_parquet(run.trips)
    grid = maps.grid
    day = maps.day_positions(trips["day"])
    origin = grid.node(trips["origin_row"].to_numpy(), trips["origin_col"].to_numpy())
    dest = grid.node(trips["dest_row"].to_numpy(), trips["dest_col"].to_numpy())
    pick = np.flatnonzero((day >= 0) & (trip_role == role) & (origin != dest))
    if max_cases is not None and len(pick) > max_cases:
        pick = np.sort(np.random.default_rng(seed).choice(pick, max_cases, replace=False))
    trip_id = trips["trip_id"].to_numpy()[pick]
    driver = driver_routes(run.moves, trip_id, grid)
    start = trips["start"].cast("int64").to_numpy()[pick]
    slot = trips["slot"].to_numpy().astype(np.int64)[pick]
    return Cases(
        trip_id=trip_id,
        vehicle=trips["vehicle_id"].to_numpy(zero_copy_only=False)[pick],
        start=start,
        day=day[pick],
        slot=slot,
        t0=seconds_of_day(start / 1000, maps.tz),
        origin=origin[pick],
        dest=dest[pick],
        real_s=trips["duration_s"].to_numpy()[pick],
        driver=driver,
        peak=maps.peak_slots()[np.clip(slot, 0, len(maps.slot_start) - 1)],
    )


def driver_routes(moves_path: Path, trip_ids: np.ndarray, grid: Grid) -> list[np.ndarray]:
    """Return each trip's recorded node sequence: the cells it left, then the cell it reached."""
    moves = read_parquet(
        moves_path,
        ["trip_id", "step", "row", "col", "direction"],
        filters=pc.field("trip_id").isin(trip_ids.tolist()),
    ).sort_by([("trip_id", "ascending"), ("step", "ascending")])
    tid = moves["trip_id"].to_numpy()
    r, c = moves["row"].to_numpy().astype(np.int64), moves["col"].to_numpy().astype(np.int64)
    d = moves["direction"].to_numpy().astype(np.int64)
    node = grid.node(r, c)
    bounds = np.searchsorted(tid, trip_ids, side="left"), np.searchsorted(tid, trip_ids, "right")
    out = []
    for a, b in zip(*bounds, strict=True):
        if a == b:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        dr, dc = DIRECTION_OFFSETS[d[b - 1]]
        last = grid.node(r[b - 1] + dr, c[b - 1] + dc)
        out.append(np.append(node[a:b], last))
    return out


def true_routes(run: Run, cases: Cases, grid: Grid) -> list[np.ndarray] | None:
    """Return each case's true driven path, origin .. destination (empty where it cannot be
    mapped: see the module's rule); None if the run has no true paths (RUN/truth/paths.parquet,
    columns day_index, trip, node, t_enter)."""
    path_file = run.truth_paths
    if not run.truth_trips.exists() or not path_file.exists():
        return None
    sim = read_parquet(
        run.truth_trips, ["day_index", "vehicle_id", "depart", "arrive"], made_by=SIMULATE
    )
    row = simulated_trip(cases, sim)
    day_index = sim["day_index"].to_numpy().astype(np.int64)
    # A path's ``trip`` counts the trips of its day: rows of one day are contiguous, in order.
    first = np.zeros(int(day_index.max()) + 1 if len(day_index) else 0, dtype=np.int64)
    days, at = np.unique(day_index, return_index=True)
    first[days] = at
    paths = read_parquet(path_file, ["day_index", "trip", "node"], made_by=SIMULATE)
    key = paths["day_index"].to_numpy().astype(np.int64) * (len(sim) + 1) + paths[
        "trip"
    ].to_numpy().astype(np.int64)
    order = np.argsort(key, kind="stable")
    key, node = key[order], paths["node"].to_numpy().astype(np.int64)[order]
    want = np.where(row >= 0, day_index[row] * (len(sim) + 1) + row - first[day_index[row]], -1)
    lo, hi = np.searchsorted(key, want, "left"), np.searchsorted(key, want, "right")
    return [
        cut_path(node[a:b], o, d) if r >= 0 else np.zeros(0, dtype=np.int64)
        for r, a, b, o, d in zip(row, lo, hi, cases.origin, cases.dest, strict=True)
    ]


def simulated_trip(cases: Cases, sim: pa.Table) -> np.ndarray:
    """Return per case the row of the simulated trips ``sim`` it records (-1 if none): the same
    vehicle's last departure at or before the case's first fix, not arrived by then."""
    names = np.array([str(v) for v in sim["vehicle_id"].to_pylist()] + list(cases.vehicle))
    _, code = np.unique(names.astype(str), return_inverse=True)
    sim_v, case_v = code[: len(sim)], code[len(sim) :]
    depart = sim["depart"].cast("int64").to_numpy()
    arrive = sim["arrive"].cast("int64").to_numpy()
    if not len(sim):
        return np.full(len(cases), -1, dtype=np.int64)
    # One sorted key (vehicle, departure); a time before every departure reads no trip.
    t_min, span = int(depart.min()), int(depart.max() - depart.min()) + 2
    order = np.lexsort((depart, sim_v))
    key = sim_v[order] * span + (depart[order] - t_min)
    at = np.clip(cases.start - t_min, -1, span - 1)
    pos = np.searchsorted(key, case_v * span + at, side="right") - 1
    row = order[np.clip(pos, 0, None)]
    hit = (pos >= 0) & (sim_v[row] == case_v) & (depart[row] <= cases.start)
    hit &= cases.start <= arrive[row]
    return np.where(hit, row, -1).astype(np.int64)


def cut_path(path: np.ndarray, origin: int, dest: int) -> np.ndarray:
    """Return ``path`` from its first visit of ``origin`` to the next visit of ``dest`` after
    it; empty if either is missing."""
    at_o = np.flatnonzero(path == origin)
    if not len(at_o):
        return np.zeros(0, dtype=np.int64)
    at_d = np.flatnonzero(path[at_o[0] :] == dest)
    if not len(at_d):
        return np.zeros(0, dtype=np.int64)
    return path[at_o[0] : at_o[0] + at_d[0] + 1].astype(np.int64)
