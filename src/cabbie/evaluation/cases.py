"""Test cases: the recorded trips of the test days (or test taxis), with the driver's route.

``Cases.queries`` is what the routers see of them (``routing.routers.Queries``): origin,
destination and departure; the recorded duration and route are the scorer's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cabbie.grid import DIRECTION_OFFSETS, Grid
from cabbie.maps import TrafficMaps
from cabbie.routing.routers import Queries
from cabbie.run import Run
from cabbie.timezone import seconds_of_day


@dataclass
class Cases:
    """One row per test trip: where and when it starts, where it ends, how long it took."""

    trip_id: np.ndarray
    vehicle: np.ndarray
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
    trips = pq.read_table(run.trips)
    grid = maps.grid
    day = maps.day_positions(trips["day"])
    origin = grid.node(trips["origin_row"].to_numpy(), trips["origin_col"].to_numpy())
    dest = grid.node(trips["dest_row"].to_numpy(), trips["dest_col"].to_numpy())
    pick = np.flatnonzero((day >= 0) & (trip_role == role) & (origin != dest))
    if max_cases is not None and len(pick) > max_cases:
        pick = np.sort(np.random.default_rng(seed).choice(pick, max_cases, replace=False))
    trip_id = trips["trip_id"].to_numpy()[pick]
    driver = driver_routes(run.moves, trip_id, grid)
    start = trips["start"].cast("int64").to_numpy()[pick] / 1000
    slot = trips["slot"].to_numpy().astype(np.int64)[pick]
    return Cases(
        trip_id=trip_id,
        vehicle=trips["vehicle_id"].to_numpy(zero_copy_only=False)[pick],
        day=day[pick],
        slot=slot,
        t0=seconds_of_day(start, maps.tz),
        origin=origin[pick],
        dest=dest[pick],
        real_s=trips["duration_s"].to_numpy()[pick],
        driver=driver,
        peak=maps.peak_slots()[np.clip(slot, 0, len(maps.slot_start) - 1)],
    )


def driver_routes(moves_path: Path, trip_ids: np.ndarray, grid: Grid) -> list[np.ndarray]:
    """Return each trip's recorded node sequence: the cells it left, then the cell it reached."""
    moves = pq.read_table(
        moves_path,
        columns=["trip_id", "step", "row", "col", "direction"],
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
