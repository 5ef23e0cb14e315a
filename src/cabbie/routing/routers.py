"""Routers: every routing method the evaluation scores, behind one interface, in one registry.

A router gets ``Queries`` (trips to route) and returns one node sequence per query; a route that
does not end at the query's destination (no path, or the step cap hit) is a failure. How long a
route takes is not the router's business: the scorer times every route on the same maps. A
router may also rank the actions at decision ``States`` (its top-k choices, scored against the
drivers' moves); one that has no notion of it returns None.

``ROUTERS`` maps a name to a factory: given the ``Setting`` (what any router may know), it
returns the routers to score, none or several (one per trained seed, say). Adding a router is
one class and one line in ``ROUTERS`` (docs/architecture.md, "Add a router").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from torch import nn

from cabbie.grid import DIRECTION_STEPS, Grid
from cabbie.maps import direction_medians, fill_blanks
from cabbie.maxent.model import METHOD as MAXENT
from cabbie.maxent.train import trained_costs
from cabbie.routing.graph import times_to
from cabbie.routing.td import td_plan
from cabbie.run import Run, read_npz
from cabbie.vin.demos import load_vin_data
from cabbie.vin.model import VINConfig
from cabbie.vin.rewards import RewardMaps
from cabbie.vin.route import plan_routes
from cabbie.vin.train import discover_vins, load_vin, top_actions

#: The methods the others are related to: regret against the oracle, saved time against the
#: driver's own route. Their factories must stay in ROUTERS.
ORACLE = "td-oracle"
DRIVER = "driver"
#: Dijkstra on the last complete slot's true map.
TRUE_LAST = "dijkstra-true-last"


@dataclass(frozen=True)
class Queries:
    """Trips to route: where and when each starts, and where it ends."""

    origin: np.ndarray  # node (``Grid.node``)
    dest: np.ndarray  # node
    day: np.ndarray  # departure day: position on the maps' day axis
    slot: np.ndarray  # departure slot
    t0: np.ndarray  # departure, seconds after local midnight

    def __len__(self) -> int:
        return len(self.origin)


@dataclass(frozen=True)
class States:
    """Decision states: in (``day``, ``slot``), at cell (``row``, ``col``), heading for ``dest``."""

    day: np.ndarray
    slot: np.ndarray
    row: np.ndarray
    col: np.ndarray
    dest: np.ndarray  # node

    def __len__(self) -> int:
        return len(self.day)


class Router(Protocol):
    """A routing method the evaluation scores."""

    @property
    def method(self) -> str:
        """The report's row this router belongs to (the seeds of a method share it)."""
        ...

    @property
    def name(self) -> str:
        """This router's own name (a trained model's directory; else the method)."""
        ...

    def plan(self, queries: Queries) -> list[np.ndarray]:
        """Return one node sequence per query, from its origin (to its destination, if found)."""
        ...

    def rank(self, states: States, k: int) -> np.ndarray | None:
        """Return [n, k]: at each state the ``k`` best actions (direction indices), best first;
        None if the method does not rank actions."""
        ...


@dataclass(frozen=True)
class Setting:
    """What every router may know: the harness hands the same one to each factory."""

    run: Run
    grid: Grid
    split: str  # how trips were split: "days" or "vehicles"
    known: np.ndarray  # [day, slot, 8, R, C] filled current maps (known when a slot begins)
    score: np.ndarray  # the maps trips meet: the truth (inf: blocked) if the run has it, else GPS
    has_truth: bool
    allowed: np.ndarray  # [8, R, C] the usable moves
    fit_days: np.ndarray  # the days fitting statistics come from (``fill_blanks``)
    slot_start: float  # when slot 0 begins, seconds after local midnight
    slot_s: float
    recorded: list[np.ndarray]  # the drivers' recorded routes of the queries to be planned


def _exact(
    maps: np.ndarray, which: np.ndarray, q: Queries, start_s: float, slot_s: float
) -> list[np.ndarray]:
    """Exact (sigma 0) time-dependent Dijkstra; on one-slot maps the static fastest route."""
    return td_plan(
        maps,
        which,
        start_s,
        int(slot_s),
        q.origin,
        q.t0,
        q.dest,
        np.zeros(len(q), dtype=np.int64),
        0.0,
    )


def dijkstra_ranks(maps: np.ndarray, allowed: np.ndarray, states: States, k: int) -> np.ndarray:
    """Return [n, k]: Dijkstra read as a policy on ``maps[day, slot]``, best actions first.

    At a state the actions rank by (move time + shortest remaining time to the destination);
    one shortest-path tree per (day, slot, destination); ties keep the direction order.
    """
    _, _, _, rows, cols = maps.shape
    s = states
    out = np.zeros((len(s), k), dtype=np.int64)
    steps = np.array(DIRECTION_STEPS)
    key = np.ravel_multi_index((s.day, s.slot), maps.shape[:2])
    for g in np.unique(key):
        sel = np.flatnonzero(key == g)
        tt = maps[s.day[sel[0]], s.slot[sel[0]]]
        dests, inv = np.unique(s.dest[sel], return_inverse=True)
        to = times_to(tt, dests)  # [dest, node]
        r, c = s.row[sel], s.col[sel]
        nr, nc = r[:, None] + steps[None, :, 0], c[:, None] + steps[None, :, 1]
        inside = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
        nxt = np.where(inside, nr * cols + nc, 0)
        q = tt[:, r, c].T + to[inv[:, None], nxt]
        q = np.where(inside & allowed[:, r, c].T, q, np.inf)
        out[sel] = np.argsort(q, axis=1, kind="stable")[:, :k]
    return out


@dataclass(frozen=True)
class StaticDijkstra:
    """Fastest route on one map per query, ``maps[day, slot]`` of the departure (no re-planning).

    ``maps``: the current maps (what is known when the trip departs) for ``dijkstra``, the
    forecast maps for ``dijkstra-predicted``, the true maps for ``dijkstra-true-map``.
    """

    method: str
    maps: np.ndarray  # [day, slot, 8, R, C], inf = no move
    allowed: np.ndarray  # [8, R, C]

    @property
    def name(self) -> str:
        return self.method

    def plan(self, queries: Queries) -> list[np.ndarray]:
        d, s = self.maps.shape[:2]
        flat = self.maps.reshape(d * s, 1, *self.maps.shape[2:])
        return _exact(flat, queries.day * s + queries.slot, queries, 0.0, 1e9)

    def rank(self, states: States, k: int) -> np.ndarray:
        return dijkstra_ranks(self.maps, self.allowed, states, k)


@dataclass(frozen=True)
class TimeDependentOracle:
    """Time-dependent fastest route on the maps the trip will meet (hindsight: the upper bound)."""

    maps: np.ndarray  # [day, slot, 8, R, C]
    slot_start: float
    slot_s: float
    method: str = ORACLE

    @property
    def name(self) -> str:
        return self.method

    def plan(self, queries: Queries) -> list[np.ndarray]:
        return _exact(self.maps, queries.day, queries, self.slot_start, self.slot_s)

    def rank(self, states: States, k: int) -> None:
        return None


@dataclass(frozen=True)
class RecordedDriver:
    """The experienced driver's own route, as recorded by GPS (``routes``: one per query)."""

    routes: list[np.ndarray]
    method: str = DRIVER

    @property
    def name(self) -> str:
        return self.method

    def plan(self, queries: Queries) -> list[np.ndarray]:
        if len(queries) != len(self.routes):
            raise ValueError(f"{len(self.routes)} recorded routes for {len(queries)} queries")
        return self.routes

    def rank(self, states: States, k: int) -> None:
        return None


@dataclass(frozen=True)
class VINRouter:
    """Routes read off a trained VIN step by step, re-planned every slot (``vin.route``); its
    ranking is the order of its Q values."""

    method: str
    name: str
    model: nn.Module
    rewards: RewardMaps  # the model's inputs
    clock_maps: np.ndarray  # [day, slot, 8, R, C]: the known maps the router advances time on
    typical: np.ndarray  # [8]
    slot_start: float
    slot_s: float

    def plan(self, queries: Queries) -> list[np.ndarray]:
        q = queries
        r = plan_routes(
            self.model,
            self.rewards,
            self.clock_maps,
            q.day,
            q.t0,
            q.origin,
            q.dest,
            slot_s=self.slot_s,
            first_slot_s=self.slot_start,
            typical=self.typical,
        )
        return [np.asarray(p, dtype=np.int64) for p in r.nodes]

    def rank(self, states: States, k: int) -> np.ndarray:
        s = states
        return top_actions(self.model, self.rewards, s.day, s.slot, s.row, s.col, s.dest, k=k)


@dataclass(frozen=True)
class MaxEntRouter:
    """MaxEnt IRL (Ziebart et al. 2008): the cheapest route under the learned move costs of the
    departure slot's current map (``maxent``; planned once at departure, no re-planning); its
    ranking is move cost + cost to go on those costs."""

    name: str
    costs: np.ndarray  # [day, slot, 8, R, C] learned costs (nats), inf = no move
    allowed: np.ndarray  # [8, R, C]
    method: str = MAXENT

    def plan(self, queries: Queries) -> list[np.ndarray]:
        return StaticDijkstra(self.method, self.costs, self.allowed).plan(queries)

    def rank(self, states: States, k: int) -> np.ndarray:
        return dijkstra_ranks(self.costs, self.allowed, states, k)


# --- the registry -----------------------------------------------------------------------------

RouterFactory = Callable[[Setting], list[Router]]


def oracle_routers(s: Setting) -> list[Router]:
    """The time-dependent oracle on the maps trips meet."""
    return [TimeDependentOracle(s.score, s.slot_start, s.slot_s)]


def driver_routers(s: Setting) -> list[Router]:
    """The drivers' recorded routes."""
    return [RecordedDriver(s.recorded)]


def dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on the current map: the last complete slot's (what the VIN's current map has)."""
    return [StaticDijkstra("dijkstra", s.known, s.allowed)]


def predicted_dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on the LSTM forecast of the departure slot (split of days, if forecast)."""
    path = s.run.forecast_npz("lstm")
    if s.split != "days" or not path.exists():
        return []
    made_by = f"cabbie forecast --run {s.run.root} --model lstm"
    pred = fill_blanks(read_npz(path, ("pred",), made_by=made_by)["pred"], s.fit_days, s.allowed)
    return [StaticDijkstra("dijkstra-predicted", pred, s.allowed)]


def true_map_dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on the true map of the departure slot: the headroom the GPS map costs."""
    return [StaticDijkstra("dijkstra-true-map", s.score, s.allowed)] if s.has_truth else []


def true_last_slot_dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on the last complete slot's true map: what ``cabbie train --current true``
    gives a VIN (its information ceiling's baseline). A move the truth blocks stays blocked
    (``fill_blanks`` would time it); slot 0, which has no last slot, is filled as the GPS maps
    are."""
    if not s.has_truth:
        return []
    last = np.full(s.score.shape, np.nan)
    last[:, 1:] = s.score[:, :-1]
    filled = np.where(np.isinf(last), np.inf, fill_blanks(last, s.fit_days, s.allowed))
    return [StaticDijkstra(TRUE_LAST, filled, s.allowed)]


def maxent_routers(s: Setting) -> list[Router]:
    """Every trained MaxEnt IRL baseline of the run (RUN/maxent/<name>); none if untrained."""
    costs = trained_costs(s.run, s.split)
    return [MaxEntRouter(name, c, s.allowed) for name, c in costs.items()]


def vin_routers(s: Setting) -> list[Router]:
    """Every trained VIN of the run (RUN/vin/<name>), seeds grouped by method."""
    out: list[Router] = []
    typical = direction_medians(s.known)
    for method, dirs in discover_vins(s.run).items():
        rewards: RewardMaps | None = None
        for d in dirs:
            model, cfg = load_vin(d)
            if rewards is None:
                forecast = str(cfg["forecast"]) if cfg["kind"] == "double" else None
                vin_cfg = VINConfig(**cfg["vin"])
                rewards, _, _ = load_vin_data(s.run, forecast, split=s.split, cfg=vin_cfg)
            out.append(
                VINRouter(method, d.name, model, rewards, s.known, typical, s.slot_start, s.slot_s)
            )
    return out


#: Every router the evaluation scores, in report order: name -> factory.
ROUTERS: dict[str, RouterFactory] = {
    ORACLE: oracle_routers,
    DRIVER: driver_routers,
    "dijkstra": dijkstra_routers,
    "dijkstra-predicted": predicted_dijkstra_routers,
    "dijkstra-true-map": true_map_dijkstra_routers,
    TRUE_LAST: true_last_slot_dijkstra_routers,
    MAXENT: maxent_routers,
    "vin": vin_routers,
}


def make_routers(setting: Setting) -> list[Router]:
    """Return the routers of every factory in ``ROUTERS``, in its order."""
    return [r for factory in ROUTERS.values() for r in factory(setting)]
