"""What a VIN learns from: the drivers' demonstrations, with the roles of their trips under the
split (``cabbie.known``: fit trips train, validation trips select the epoch, test trips are
scored), and the model's inputs on what is known at departure.

A demonstration is one move of a recorded trip: the state (day, slot, cell, destination) and the
action the driver took there (demos.parquet, on a day the maps have).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from cabbie.known import DEMO_COLUMNS, Known, Roles, build_known, current_maps, run_roles
from cabbie.maps import TrafficMaps
from cabbie.run import Run, read_parquet
from cabbie.vin.model import VINConfig
from cabbie.vin.rewards import InputFit, RewardMaps, fit_inputs, reward_maps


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


def load_demonstrations(run: Run, maps: TrafficMaps, roles: Roles) -> Demonstrations:
    """Return RUN's demonstrations on the days of ``maps`` with the trips' ``roles``."""
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    return demonstrations(read_parquet(run.demos, DEMO_COLUMNS), trips, maps, roles)


def load_vin_data(
    run: Run, forecast: str | None, *, split: str = "days", cfg: VINConfig | None = None
) -> tuple[RewardMaps, Demonstrations, Roles, Known, InputFit]:
    """Return what training a VIN on RUN needs: its inputs (with the named forecast, if any),
    the demonstrations, the trips' roles, what is known at departure and the fitted input
    transform (to save with the model)."""
    cfg = cfg or VINConfig()
    maps = TrafficMaps.load(run.ttm)
    known = build_known(run, split, maps=maps)
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    roles = run_roles(run, maps, trips, split)
    demonstrated = demonstrations(read_parquet(run.demos, DEMO_COLUMNS), trips, maps, roles)
    cur = known.current_raw if cfg.current == "last" else current_maps(run, maps, cfg.current)
    moves = demonstrated.move_counts("fit", maps.grid.rows, maps.grid.cols)
    fit = fit_inputs(known, cfg, current_raw=cur, ttm=maps.ttm, fit_moves=moves)
    rewards = reward_maps(known, cfg, fit, forecast=forecast, current_raw=cur)
    return rewards, demonstrated, roles, known, fit
