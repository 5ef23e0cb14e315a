"""What a VIN learns from: the split of trips into roles and the drivers' demonstrations.

Two splits. ``days``: the run's one split of days (RUN/split.json, :meth:`cabbie.run.Run.split`,
shared with the forecasts and the evaluation): trips of fitting days train, of validation days
select the epoch, of test days are scored. ``vehicles``: taxis are split by a stable hash of
their id (CRC-32 % 5: 0 test, 1 validation, else fit), for one-slot data such as the T-Drive
sample; every day is a fitting day.

A demonstration is one move of a recorded trip: the state (day, slot, cell, destination) and the
action the driver took there (demos.parquet, on a day the maps have).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from cabbie.errors import CabbieError
from cabbie.maps import TrafficMaps
from cabbie.run import Run, read_parquet, read_split
from cabbie.vin.model import VINConfig
from cabbie.vin.rewards import RewardMaps, load_rewards

SPLITS = ("days", "vehicles")
HOLDOUT = 5  # vehicles split: vehicle hash % 5 == 0 -> test, == 1 -> validation, else fit
VEHICLE_RULE = "crc32(vehicle_id) % 5: 0 test, 1 val, else fit"
ROLES = ("fit", "val", "test")

#: The columns of demos.parquet that the demonstrations are made of.
DEMO_COLUMNS = ["trip_id", "day", "slot", "row", "col", "dest_row", "dest_col", "action"]


@dataclass(frozen=True)
class Roles:
    """The role of every trip (fit / val / test, or none for a day without a role) and the days
    whose statistics a model may be fitted on."""

    split: str  # "days" or "vehicles"
    trip: np.ndarray  # [row of trips.parquet] role
    fit_days: np.ndarray  # positions on the maps' day axis

    def counts(self) -> dict[str, int]:
        """Return the number of trips of each role."""
        return {r: int(np.sum(self.trip == r)) for r in ROLES}


@dataclass(frozen=True)
class Demonstrations:
    """The labels a VIN imitates: per demonstration the state and the driver's action.

    States are (``day`` on the maps' axis, departure ``slot`` of the trip, cell ``row``/``col``,
    destination node ``dest``); ``action`` is the direction index the driver moved in; ``role``
    says whether it trains (fit), selects the epoch (val) or is scored (test).
    """

    day: np.ndarray
    slot: np.ndarray
    row: np.ndarray
    col: np.ndarray
    dest: np.ndarray
    action: np.ndarray
    role: np.ndarray

    def __len__(self) -> int:
        return len(self.action)

    def states(self, idx: np.ndarray) -> tuple[np.ndarray, ...]:
        """Return (day, slot, row, col, dest) of the demonstrations ``idx``."""
        return self.day[idx], self.slot[idx], self.row[idx], self.col[idx], self.dest[idx]

    def move_counts(self, role: str, rows: int, cols: int) -> np.ndarray:
        """Return [8, rows, cols]: how many demonstrations of ``role`` took each move."""
        i = self.of_role(role)
        out = np.zeros((8, rows, cols))
        np.add.at(out, (self.action[i], self.row[i], self.col[i]), 1.0)
        return out

    def of_role(self, role: str) -> np.ndarray:
        """Return the indices of the demonstrations of ``role``."""
        return np.flatnonzero(self.role == role)


def vehicle_roles(vehicles: np.ndarray) -> np.ndarray:
    """Return fit / val / test per vehicle id, from a stable hash of the id (CRC-32)."""
    h = np.array([zlib.crc32(str(v).encode()) % HOLDOUT for v in vehicles])
    return np.where(h == 0, "test", np.where(h == 1, "val", "fit"))


def run_roles(run: Run, maps: TrafficMaps, trips: pa.Table, split: str) -> Roles:
    """Return the roles of RUN's trips under ``split`` (see the module doc)."""
    if split not in SPLITS:
        raise CabbieError(f"--split {split!r}: choose one of {', '.join(SPLITS)}")
    if split == "vehicles":
        trip_role = vehicle_roles(trips["vehicle_id"].to_numpy(zero_copy_only=False))
        return Roles(split, trip_role, np.arange(len(maps.day)))
    n = len(maps.day)
    days = read_split(run.split_path, n) if run.split_path.exists() else run.split(n)
    role = np.array(days.roles(len(maps.day)))
    tday = maps.day_positions(trips["day"])
    trip_role = np.where(tday >= 0, role[np.maximum(tday, 0)], "none")
    return Roles(split, trip_role, np.array(days.fit, dtype=np.int64))


def passable_cells(demos: pa.Table, maps: TrafficMaps) -> np.ndarray:
    """Return [R, C]: the cells some demonstration leaves or ends in (the others are blocked)."""
    visited = np.zeros((maps.grid.rows, maps.grid.cols), dtype=bool)
    visited[demos["row"].to_numpy(), demos["col"].to_numpy()] = True
    visited[demos["dest_row"].to_numpy(), demos["dest_col"].to_numpy()] = True
    return visited


def demonstrations(
    demos: pa.Table, trips: pa.Table, maps: TrafficMaps, roles: Roles
) -> Demonstrations:
    """Return the demonstrations of ``demos`` (demos.parquet) on the days of ``maps``."""
    day = maps.day_positions(demos["day"])
    tid = trips["trip_id"].to_numpy()
    order = np.argsort(tid)
    trip_pos = order[np.searchsorted(tid[order], demos["trip_id"].to_numpy())]
    keep = day >= 0

    def col(name: str) -> np.ndarray:
        return demos[name].to_numpy().astype(np.int64)[keep]

    return Demonstrations(
        day=day[keep],
        slot=col("slot"),
        row=col("row"),
        col=col("col"),
        dest=maps.grid.node(col("dest_row"), col("dest_col")),
        action=col("action"),
        role=roles.trip[trip_pos][keep],
    )


def load_vin_data(
    run: Run, forecast: str | None, *, split: str = "days", cfg: VINConfig | None = None
) -> tuple[RewardMaps, Demonstrations, Roles]:
    """Return RUN's model inputs (with the named forecast, if any), demonstrations and roles."""
    maps = TrafficMaps.load(run.ttm)
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    demos = read_parquet(run.demos, DEMO_COLUMNS)
    roles = run_roles(run, maps, trips, split)
    demonstrated = demonstrations(demos, trips, maps, roles)
    rewards = load_rewards(
        run,
        maps,
        split=split,
        fit_days=roles.fit_days,
        fit_trips=trips["trip_id"].to_numpy()[roles.trip == "fit"],
        passable=passable_cells(demos, maps),
        forecast=forecast,
        cfg=cfg or VINConfig(),
        fit_moves=demonstrated.move_counts("fit", maps.grid.rows, maps.grid.cols),
    )
    return rewards, demonstrated, roles
