"""What may be known at departure: the current maps (raw and filled), the forecasts, the allowed
moves and the fitting days of a run under its split, built once by :func:`build_known`.

Routers take a :class:`Known` at call time (``plan(queries, known)``), so the evaluation, the
service and the closed loop hand over what a trip may know and never reach inside a router;
the loop hands one whose current map is its own simulation's (:meth:`Known.with_current`).

Two splits. ``days``: the run's one split of days (RUN/split.json, :meth:`cabbie.run.Run.split`,
shared with the forecasts and the evaluation): trips of fitting days train, of validation days
select the epoch, of test days are scored; the current map of slot s is that day's map of slot
s - 1 (the last complete one). ``vehicles``: taxis are split by a stable hash of their id
(CRC-32 % 5: 0 test, 1 validation, else fit), for one-slot data such as the T-Drive sample;
every day is a fitting day, the current map is the slot's own map made from the fit taxis'
moves only, and the one "forecast" is the mean over days of those maps (a historical prior).

Two networks (``network``). ``grid``: a node per cell, maps [day, slot, 8, R, C]. ``roads``: the
run's road network (RUN/roads) as its line graph (``graph.line_graph``: a node per road edge, a
graph edge per turn, costed by the time of the edge turned onto; only the turns the network
allows where it records them, RUN/roads/turns.parquet: SUMO's connections), maps
[day, slot, edge] from
RUN/roads/etm.npz (the ttm.npz axes), forecasts from RUN/roads/forecast/<model>/forecast.npz
(the grid forecast's arrays), blanks filled by ``maps.fill_edge_blanks``; a route is the road
edges driven, a decision the next edge. Roads take the split of days only.

Neither the truth nor the maps of the slot being driven are in a ``Known``: routers that read
them (the oracle, the true-map Dijkstras, the information ceilings) load them themselves and say
so (``Router.uses_truth``).
"""

from __future__ import annotations

import warnings
import zlib
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar, cast

import numpy as np
import pyarrow as pa

from cabbie.db import connect
from cabbie.errors import CabbieError
from cabbie.graph import Graph, grid_graph, line_graph
from cabbie.grid import DIRECTION_OFFSETS, Grid
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.ttm import build_ttm
from cabbie.maps import TYPICAL_S, TrafficMaps, fill_blanks, fill_edge_blanks
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.roads.network import RoadNetwork, read_network
from cabbie.run import Run, RunError, damaged, read_npz, read_parquet, read_split
from cabbie.specs import CURRENT_MAPS, NETWORKS, SPLITS, TRUE_CURRENT_MAPS

HOLDOUT = 5  # vehicles split: vehicle hash % 5 == 0 -> test, == 1 -> validation, else fit
VEHICLE_RULE = "crc32(vehicle_id) % 5: 0 test, 1 val, else fit"
ROLES = ("fit", "val", "test")
#: The least traverse time (seconds) a forecast is read as (see ``forecast_maps``).
FORECAST_FLOOR_S = 1.0
#: A move the true current map blocks (a river) costs this many typical moves there.
BLOCKED_MOVES = 50.0

T = TypeVar("T")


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


@dataclass(frozen=True, eq=False)
class Known:
    """What a trip may know when it departs, on the run's axes (days, slots, network)."""

    grid: Grid
    graph: Graph
    split: str
    day: np.ndarray  # the maps' dates
    slot_start: np.ndarray  # seconds after local midnight of each slot's start
    slot_s: float
    tz: str
    current_raw: np.ndarray  # [day, slot, *edges] seconds known when the slot begins (NaN: none)
    current: np.ndarray  # the same, filled (``filled``; inf: no move)
    allowed: np.ndarray  # [*edges] the usable moves (grid: between cells some driver went to)
    fit_days: np.ndarray  # the days fitting statistics come from
    forecasts: dict[str, np.ndarray] = field(default_factory=dict)  # raw, by forecaster
    #: Forecasters whose output exists but a router may not read (with the reason).
    refused: dict[str, str] = field(default_factory=dict)
    #: "grid" (edges are moves [8, R, C]) or "roads" (edges are road edges [E]; ``graph`` is
    #: the road network's line graph, ``roads`` the network).
    network: str = "grid"
    roads: RoadNetwork | None = None
    #: What routers derive from this knowledge (their inputs, filled forecasts), made once:
    #: lives and dies with it, never copied into another Known.
    _memo: dict[Hashable, Any] = field(default_factory=dict, init=False, repr=False)

    @property
    def first_slot_s(self) -> float:
        return float(self.slot_start[0])

    def predicted(self, name: str) -> np.ndarray:
        """Return the raw predicted maps of forecaster ``name`` (seconds, NaN: none); under the
        vehicle split the historical prior whatever the name. RunError if there is none."""
        if self.split == "vehicles":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # entries never observed
                return np.broadcast_to(np.nanmean(self.current_raw, axis=0), self.current.shape)
        if name in self.forecasts:
            return self.forecasts[name]
        if name in self.refused:
            raise RunError(self.refused[name])
        raise RunError(f"no forecast {name!r} in this run: run `cabbie forecast --model {name}`")

    def memo(self, key: Hashable, make: Callable[[], T]) -> T:
        """Return what ``make`` returns, made once per ``key`` for this knowledge."""
        if key not in self._memo:
            self._memo[key] = make()
        return cast(T, self._memo[key])

    def filled(self, maps: np.ndarray) -> np.ndarray:
        """Return ``maps`` filled the one way every router and score sees (``fill_blanks``;
        on roads ``fill_edge_blanks``)."""
        if self.roads is not None:
            return fill_edge_blanks(maps, self.fit_days, self.roads.free_time)
        return fill_blanks(maps, self.fit_days, self.allowed)

    @property
    def n_edges(self) -> int:
        """Return how many entries a map of one slot has (moves or road edges)."""
        return int(np.prod(self.current.shape[2:]))

    def with_current(self, day: int, slot: int, current: np.ndarray) -> Known:
        """Return this knowledge with ``current`` [*edges] (seconds, NaN: none) as day
        ``day``'s current map from slot ``slot`` on (the closed loop's own measurements)."""
        raw = self.current_raw.copy()
        raw[day, slot:] = current[None]
        return replace(self, current_raw=raw, current=self.filled(raw))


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


def allowed_moves(passable: np.ndarray) -> np.ndarray:
    """Return allowed[8, R, C]: the move stays on the map and joins two passable cells."""
    rows, cols = passable.shape
    out = np.zeros((8, rows, cols), dtype=bool)
    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS.tolist()):
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        out[d, r0:r1, c0:c1] = (
            passable[r0 + dr : r1 + dr, c0 + dc : c1 + dc] & passable[r0:r1, c0:c1]
        )
    return out


def current_maps(run: Run, maps: TrafficMaps, which: str) -> np.ndarray:
    """Return the current map of every (day, slot) in seconds (NaN: no entry) under the split
    of days: "last", the last complete slot's GPS map (slot 0 has none); "own", the slot's own
    GPS map; "true", the last complete slot's true map (RUN/truth), a move the truth blocks
    costing ``BLOCKED_MOVES`` typical moves (GPS where the truth has no day); "own-true", the
    slot's own true map, so blocked: what the drivers see. All but "last" are information
    ceilings. RunError for "true" and "own-true" on a run without truth."""
    if which not in CURRENT_MAPS:
        raise RunError(f"current map {which!r}: choose one of {', '.join(CURRENT_MAPS)}")
    if which == "own":
        return maps.ttm.astype(np.float64)
    src = maps.ttm
    if which in TRUE_CURRENT_MAPS:
        if not run.has_truth:
            raise RunError(f"{run.root} has no true maps (RUN/truth): --current {which} needs them")
        truth = TrafficMaps.load(run.truth_ttm).on_days(maps.day)
        covered = np.asarray(np.isfinite(truth).any(axis=(1, 2, 3, 4)))
        blocked = np.where(np.isfinite(truth), truth, BLOCKED_MOVES * TYPICAL_S)
        src = np.where(covered[:, None, None, None, None], blocked, maps.ttm)
        if which == "own-true":
            return src.astype(np.float64)
    known = np.full(src.shape, np.nan)
    known[:, 1:] = src[:, :-1]
    return known


def fit_vehicle_maps(run: Run, fit_trips: np.ndarray, maps: TrafficMaps) -> np.ndarray:
    """Return the TTM built from the moves of ``fit_trips`` only, on ``maps``' day axis."""
    cfg = IngestConfig.from_dict(run.read_manifest()["config"])
    ids = ",".join(str(int(i)) for i in fit_trips) or "NULL"
    sub = build_ttm(connect(), run.moves, maps.grid, cfg, where=f"trip_id IN ({ids})")
    return sub.on_days(maps.day)


def forecast_maps(
    run: Run, forecast: str, fit_days: np.ndarray, *, path: Path | None = None
) -> np.ndarray:
    """Return RUN/forecast/<forecast>'s predicted maps (or those of ``path``: an edge
    forecast); it must be made on the run's split and forecast the training days (out of
    sample)."""
    roads = path is not None
    path = path or run.forecast_npz(forecast)
    made_by = f"cabbie forecast --run {run.root} --model {forecast}" + (
        " --network roads" if roads else ""
    )
    z = read_npz(path, ("pred", "role", "fold"), made_by=made_by)
    pred, role = z["pred"], z["role"].astype(str)
    if not np.array_equal(np.flatnonzero(role == "fit"), fit_days):
        raise RunError(f"{path} was made on another split of days than {run.split_path}")
    if (np.asarray(z["fold"])[np.isin(role, ("fit", "val"))] < 0).any():
        raise RunError(
            f"{path} forecasts the test days only (--folds 0), so a VIN has no forecast of its "
            f"training days; run `{made_by} --folds 3`"
        )
    # A traverse time is positive; the LSTM and the GP extrapolate below 0 on rare entries (a
    # planner's Dijkstra on a negative cost is wrong), so what routers read is floored.
    return np.maximum(np.asarray(pred), FORECAST_FLOOR_S)  # NaN (no forecast) stays NaN


def run_forecasts(
    run: Run, fit_days: np.ndarray, shape: tuple[int, ...], network: str
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Return RUN's forecasts on ``network`` a router may read (``forecast_maps``), by name,
    and those it may not, with the reason; a forecast of other maps' shape (another run's) is
    an error, never planned on."""
    forecasts, refused = {}, {}
    for path in sorted(run.forecast_root_of(network).glob("*/forecast.npz")):
        name = path.parent.name
        try:
            pred = forecast_maps(run, name, fit_days, path=path if network == "roads" else None)
        except RunError as exc:
            refused[name] = str(exc)
            continue
        if pred.shape != shape:
            maps = "edge maps" if network == "roads" else "maps"
            why = ValueError(f"pred of shape {pred.shape}, the {maps}' is {shape}")
            made_by = f"cabbie forecast --run {run.root} --model {name} --network {network}"
            raise damaged(path, why, made_by)
        forecasts[name] = pred
    return forecasts, refused


#: The columns of demos.parquet that passable cells and demonstrations are read from.
DEMO_COLUMNS = ["trip_id", "day", "slot", "row", "col", "dest_row", "dest_col", "action"]


def build_known(
    run: Run, split: str = "days", *, maps: TrafficMaps | None = None, network: str = "grid"
) -> Known:
    """Return what RUN's trips may know at departure under ``split`` on ``network`` (see the
    module doc)."""
    if network not in NETWORKS:
        raise CabbieError(f"--network {network!r}: choose one of {', '.join(NETWORKS)}")
    maps = maps or TrafficMaps.load(run.ttm)
    if network == "roads":
        return build_road_known(run, split, maps)
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    roles = run_roles(run, maps, trips, split)
    allowed = allowed_moves(passable_cells(read_parquet(run.demos, DEMO_COLUMNS), maps))
    if split == "days":
        raw = current_maps(run, maps, "last")
    else:
        raw = fit_vehicle_maps(run, trips["trip_id"].to_numpy()[roles.trip == "fit"], maps)
    forecasts: dict[str, np.ndarray] = {}
    refused: dict[str, str] = {}
    if split == "days":
        forecasts, refused = run_forecasts(run, roles.fit_days, maps.ttm.shape, "grid")
    grid = maps.grid
    return Known(
        grid=grid,
        graph=grid_graph(grid.rows, grid.cols),
        split=split,
        day=maps.day,
        slot_start=maps.slot_start,
        slot_s=float(maps.slot_s),
        tz=maps.tz,
        current_raw=raw,
        current=fill_blanks(raw, roles.fit_days, allowed),
        allowed=allowed,
        fit_days=roles.fit_days,
        forecasts=forecasts,
        refused=refused,
    )


#: What makes RUN/roads: the network, then the matching (edge maps, edge demonstrations).
ROADS_MADE_BY = "cabbie roads --run RUN --net PATH, then cabbie match --run RUN"


def road_network(run: Run) -> RoadNetwork:
    """Return RUN's road network (RunError naming the commands if it has none)."""
    if not run.road_edges.exists() or not run.road_nodes.exists():
        raise RunError(f"{run.root} has no road network (RUN/roads): run `{ROADS_MADE_BY}`")
    return read_network(run.road_nodes, run.road_edges, run.road_turns)


def road_maps(run: Run, net: RoadNetwork) -> EdgeMaps:
    """Return RUN's GPS edge maps, checked against its network and ttm.npz's axes."""
    if not run.etm.exists():
        raise RunError(f"{run.root} has no edge maps ({run.etm}): run `cabbie match --run RUN`")
    etm = EdgeMaps.load(run.etm)
    if etm.etm.shape[-1] != net.n_edges or not np.array_equal(etm.edge_id, net.edge_id):
        why = ValueError(f"{etm.etm.shape[-1]} edges, the network has {net.n_edges}")
        raise damaged(run.etm, why, f"cabbie match --run {run.root}")
    return etm


def with_true_last(known: Known, truth: np.ndarray) -> Known:
    """Return ``known`` with the true map of the last complete slot as each slot's current map
    (slot 0 knows nothing, as with the GPS maps): complete and exact, the kind of current map
    the closed loop measures. Reading it offline is reading the truth (an information
    ceiling)."""
    raw = np.full(truth.shape, np.nan)
    raw[:, 1:] = truth[:, :-1]
    return replace(known, current_raw=raw, current=known.filled(raw))


def road_truth(run: Run, gps: EdgeMaps) -> np.ndarray | None:
    """Return RUN/truth/etm.npz on the GPS edge maps' days and edges (NaN: no true entry), or
    None without it."""
    if not run.truth_etm.exists():
        return None
    truth = EdgeMaps.load(run.truth_etm)
    out = np.full(gps.etm.shape, np.nan)
    days = {d: i for i, d in enumerate(truth.day.tolist())}
    edges = {e: i for i, e in enumerate(truth.edge_id.tolist())}
    col = np.array([edges.get(e, -1) for e in gps.edge_id.tolist()], dtype=np.int64)
    for i, d in enumerate(gps.day.tolist()):
        if d in days:
            row = truth.etm[days[d]].astype(np.float64)[:, np.maximum(col, 0)]
            out[i] = np.where(col[None] >= 0, row, np.nan)
    return out


def build_road_known(run: Run, split: str, maps: TrafficMaps) -> Known:
    """Return what RUN's trips may know at departure on its road network: the last complete
    slot's GPS edge map as the current map, the edge forecasts of RUN/roads/forecast."""
    if split != "days":
        raise CabbieError(f"--split {split!r}: routers on roads take the split of days only")
    net = road_network(run)
    etm = road_maps(run, net)
    if etm.etm.shape[:2] != maps.ttm.shape[:2]:
        why = ValueError(f"[day, slot] {etm.etm.shape[:2]}, ttm.npz's {maps.ttm.shape[:2]}")
        raise damaged(run.etm, why, f"cabbie match --run {run.root}")
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    roles = run_roles(run, maps, trips, split)
    raw = np.full(etm.etm.shape, np.nan)
    raw[:, 1:] = etm.etm[:, :-1]
    forecasts, refused = run_forecasts(run, roles.fit_days, etm.etm.shape, "roads")
    return Known(
        grid=maps.grid,
        graph=line_graph(net.u, net.v, turns=net.turns),
        split=split,
        day=maps.day,
        slot_start=maps.slot_start,
        slot_s=float(maps.slot_s),
        tz=maps.tz,
        current_raw=raw,
        current=fill_edge_blanks(raw, roles.fit_days, net.free_time),
        allowed=np.ones(net.n_edges, dtype=bool),
        fit_days=roles.fit_days,
        forecasts=forecasts,
        refused=refused,
        network="roads",
        roads=net,
    )
