"""Routers: every routing method, behind one interface, in one registry.

A router gets ``Queries`` (trips to route) and a :class:`~cabbie.known.Known` (what may be known
when they depart) and returns one node sequence per query; a route that does not end at the
query's destination (no path, or the step cap hit) is a failure. How long a route takes is not
the router's business: the scorer times every route on the same maps. A router may also rank
the actions at decision ``States`` (its top-k choices, scored against the drivers' moves); one
that has no notion of it returns None. Data comes in at call time, learned state lives in the
router (scikit-learn's rule), so the loop can hand a router its own current maps.

Each router declares what it is: ``uses_truth`` (it reads the truth, or the very trips it is
scored on: the oracle, the true-map Dijkstras, the information ceilings, the recorded driver;
never a default, never served unflagged, never driven in the loop) and ``plans`` ("compiled":
a numba search of well under a millisecond; "torch": a model's forward pass).

``ROUTERS`` maps a name to a factory: given the ``Setting`` (the run, what is known, and the
scoring maps for the routers that read the truth), it returns the routers to score, none or
several (one per trained seed, say). Adding a router is one class and one line in ``ROUTERS``
(docs/architecture.md, "Add a router").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import nn

from cabbie.graph import Graph, rank_actions, td_plan
from cabbie.known import Known, current_maps
from cabbie.maps import TrafficMaps, direction_medians, never_seen
from cabbie.maxent.model import METHOD as MAXENT
from cabbie.maxent.train import cost_maps, trained_models
from cabbie.run import Run
from cabbie.vin.demos import load_vin_data
from cabbie.vin.edges import EdgeConfig, EdgeCost, EdgeInputs, turn_costs, turn_graph
from cabbie.vin.edgetrain import discover_edge_models, load_edge_model
from cabbie.vin.model import VINConfig
from cabbie.vin.rewards import InputFit, RewardMaps, reward_maps
from cabbie.vin.route import plan_routes
from cabbie.vin.train import discover_vins, load_inputs, load_vin, top_actions

#: The methods the others are related to: regret against the oracle, saved time against the
#: driver's own route. Their factories must stay in ROUTERS.
ORACLE = "td-oracle"
DRIVER = "driver"
#: Dijkstra on the last complete slot's true map.
TRUE_LAST = "dijkstra-true-last"
#: The forecast ``dijkstra-predicted`` plans on.
PREDICTED_BY = "lstm"
#: How a router plans (``Router.plans``).
COMPILED, TORCH = "compiled", "torch"


@dataclass(frozen=True)
class Queries:
    """Trips to route: where and when each starts, and where it ends."""

    origin: np.ndarray  # node
    dest: np.ndarray  # node
    day: np.ndarray  # departure day: position on the maps' day axis
    slot: np.ndarray  # departure slot
    t0: np.ndarray  # departure, seconds after local midnight

    def __len__(self) -> int:
        return len(self.origin)


@dataclass(frozen=True)
class States:
    """Decision states: in (``day``, ``slot``), at cell (``row``, ``col``), heading for ``dest``;
    on roads at graph node ``node`` (the road edge just driven; ``row`` and ``col`` unused)."""

    day: np.ndarray
    slot: np.ndarray
    row: np.ndarray
    col: np.ndarray
    dest: np.ndarray  # node
    node: np.ndarray | None = None  # the graph node (None: the cell ``row``, ``col``)

    def __len__(self) -> int:
        return len(self.day)

    def nodes(self, known: Known) -> np.ndarray:
        """Return the graph node of each state."""
        return self.node if self.node is not None else self.row * known.grid.cols + self.col


class Router(Protocol):
    """A routing method: plans routes and ranks actions on what is known at departure."""

    @property
    def method(self) -> str:
        """The report's row this router belongs to (the seeds of a method share it)."""
        ...

    @property
    def name(self) -> str:
        """This router's own name (a trained model's directory; else the method)."""
        ...

    @property
    def uses_truth(self) -> bool:
        """Whether it reads the truth or the trips it is scored on (hindsight)."""
        ...

    @property
    def plans(self) -> str:
        """How it plans: ``COMPILED`` or ``TORCH``."""
        ...

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        """Return one node sequence per query, from its origin (to its destination, if found)."""
        ...

    def rank(self, states: States, known: Known, k: int) -> np.ndarray | None:
        """Return [n, k]: at each state the ``k`` best actions (direction indices; on roads
        positions in ``known.graph.actions[node]``), best first; None if the method does not
        rank actions."""
        ...


@dataclass(frozen=True)
class Setting:
    """What the factories build routers from: the run (its trained models), what is known, and
    for the routers that read the truth the maps trips meet."""

    run: Run
    known: Known
    score: np.ndarray | None  # the truth (inf: blocked) if the run has it, else GPS; None: none
    has_truth: bool
    recorded: list[np.ndarray]  # the drivers' recorded routes of the queries to be planned


def static_plan(
    known: Known, maps: np.ndarray, q: Queries, graph: Graph | None = None
) -> list[np.ndarray]:
    """Return the fastest route of each query on ``maps[day, slot]`` of its departure (on
    ``graph``, whose edges the maps cost; ``known.graph`` when None)."""
    d, s = maps.shape[:2]
    flat = maps.reshape(d * s, 1, *maps.shape[2:])
    g = graph or known.graph
    return td_plan(g, flat, q.day * s + q.slot, 0.0, 1e9, q.origin, q.t0, q.dest)


def static_rank(
    known: Known, maps: np.ndarray, states: States, k: int, graph: Graph | None = None
) -> np.ndarray:
    """Return [n, k]: shortest paths read as a policy on ``maps[day, slot]``, best first."""
    s, g = states, graph or known.graph
    allowed = known.allowed if graph is None else None
    return rank_actions(g, maps, s.day, s.slot, s.nodes(known), s.dest, k, allowed)


@dataclass(frozen=True)
class CurrentDijkstra:
    """Fastest route on the current map of the departure slot (what is known; no re-planning)."""

    method: str = "dijkstra"
    uses_truth: bool = False
    plans: str = COMPILED

    @property
    def name(self) -> str:
        return self.method

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        return static_plan(known, known.current, queries)

    def rank(self, states: States, known: Known, k: int) -> np.ndarray:
        return static_rank(known, known.current, states, k)


@dataclass(frozen=True)
class ForecastDijkstra:
    """Fastest route on the forecast (``forecast``) of the departure slot."""

    forecast: str
    method: str = "dijkstra-predicted"
    uses_truth: bool = False
    plans: str = COMPILED

    @property
    def name(self) -> str:
        return self.method

    def maps(self, known: Known) -> np.ndarray:
        fc = self.forecast
        return known.memo(("filled", fc), lambda: known.filled(known.predicted(fc)))

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        return static_plan(known, self.maps(known), queries)

    def rank(self, states: States, known: Known, k: int) -> np.ndarray:
        return static_rank(known, self.maps(known), states, k)


#: The forecast the live map fades into (a history forecast: its later slots of a day are
#: known at departure, made from earlier days only) and how many slots ahead the fade reaches
#: (beyond them the forecast alone).
FADE_INTO, FADE_SLOTS = "ha", 6
#: The fade ``dijkstra-fade`` uses: None, fitted on the fitting days (``fit_fade``); else the
#: half-life in slots of today's deviation (inf: it lasts). Chosen on the validation days of the
#: spider city's default seed (``bench/road_val.py --fade``, docs/results.md).
FADE_HALF_LIFE: float | None = None


def fade_betas(known: Known, half_life: float | None, forecast: str = FADE_INTO) -> np.ndarray:
    """Return beta[k] of ``FadingDijkstra``: fitted where ``half_life`` is None, else
    0.5 ** (k / half_life) (the departure slot keeps the whole deviation)."""
    if half_life is None:
        return fit_fade(known, forecast)
    return np.asarray(0.5 ** (np.arange(FADE_SLOTS) / half_life), dtype=np.float64)


def fit_fade(known: Known, forecast: str = FADE_INTO, slots: int = FADE_SLOTS) -> np.ndarray:
    """Return beta[k], k < ``slots``: how much of today's deviation from ``forecast`` persists
    k slots on. Least squares through 0 of log(map of slot s+k / forecast of s+k) on log(current
    map at s / forecast of s) over the fitting days' entries where all four are known (the
    current map of slot s is the map of s - 1, so slot s+k's map is ``current_raw[s+k+1]``),
    clipped to [0, 1]: a deviation is kept at most whole, never reversed."""
    fc = known.predicted(forecast)[known.fit_days]
    cur = known.current_raw[known.fit_days]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.log(cur / fc)
    n_slots = cur.shape[1]
    beta = np.zeros(slots)
    for k in range(min(slots, n_slots - 1)):
        span = n_slots - k - 1  # departures s whose slot s+k has a map (s+k+1 < n_slots)
        with np.errstate(divide="ignore", invalid="ignore"):
            y = np.log(cur[:, k + 1 : k + 1 + span] / fc[:, k : k + span])
        xs = x[:, :span]
        ok = np.isfinite(xs) & np.isfinite(y)
        den = float(np.sum(xs[ok] ** 2))
        beta[k] = float(np.clip(np.sum(xs[ok] * y[ok]) / den, 0.0, 1.0)) if den > 0 else 0.0
    return beta


@dataclass(frozen=True)
class FadingDijkstra:
    """Time-dependent fastest route on the current map fading into a history forecast: slot
    s+k of a trip departing in slot s is expected at forecast[s+k] x (current / forecast[s]) **
    beta[k] (``fit_fade``; both filled as every router sees them, an edge with no current
    measurement keeps the forecast). Live traffic
    blended into history as Valhalla does, the fade learnt from the run's fitting days rather
    than set by hand. On roads (the grid's maps have no history forecast of later slots)."""

    forecast: str = FADE_INTO
    half_life: float | None = FADE_HALF_LIFE  # ``fade_betas``
    method: str = "dijkstra-fade"
    uses_truth: bool = False
    plans: str = COMPILED

    @property
    def name(self) -> str:
        return self.method

    def betas(self, known: Known) -> np.ndarray:
        """Return beta[k], how much of today's deviation is expected k slots on."""
        return fade_betas(known, self.half_life, self.forecast)

    def expected(self, known: Known, day: int, slot: int) -> np.ndarray:
        """Return [slot, *edges]: the times a trip departing in (``day``, ``slot``) expects."""
        fc = self.forecast
        history = known.memo(("filled", fc), lambda: known.filled(known.predicted(fc)))[day]
        beta = known.memo(("fade", fc, self.half_life), lambda: self.betas(known))
        now, raw = known.current[day, slot], known.current_raw[day, slot]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.log(raw / history[slot])  # the filled forecast: every measured edge counts
        x = np.where(np.isfinite(x), x, 0.0)
        out = np.array(history, dtype=np.float64)
        out[:slot] = now
        ahead = min(len(beta), out.shape[0] - slot)
        out[slot : slot + ahead] *= np.exp(beta[:ahead, None] * x.reshape(1, -1)).reshape(
            (ahead, *x.shape)
        )
        return out

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        q = queries
        keys = np.stack([q.day, q.slot], axis=1)
        groups, which = np.unique(keys, axis=0, return_inverse=True)
        costs = np.stack([self.expected(known, int(d), int(s)) for d, s in groups])
        return td_plan(
            known.graph, costs, which.reshape(-1), known.first_slot_s, known.slot_s,
            q.origin, q.t0, q.dest,
        )  # fmt: skip

    def rank(self, states: States, known: Known, k: int) -> None:
        return None


@dataclass(frozen=True)
class HindsightDijkstra:
    """Fastest route on maps no trip has at departure (the true departure-slot or last-slot
    map): the headroom the information costs."""

    method: str
    maps: np.ndarray  # [day, slot, 8, R, C], inf = no move
    uses_truth: bool = True
    plans: str = COMPILED

    @property
    def name(self) -> str:
        return self.method

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        return static_plan(known, self.maps, queries)

    def rank(self, states: States, known: Known, k: int) -> np.ndarray:
        return static_rank(known, self.maps, states, k)


@dataclass(frozen=True)
class TimeDependentOracle:
    """Time-dependent fastest route on the maps the trip will meet (hindsight: the upper bound)."""

    maps: np.ndarray  # [day, slot, 8, R, C]
    method: str = ORACLE
    uses_truth: bool = True
    plans: str = COMPILED

    @property
    def name(self) -> str:
        return self.method

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        q = queries
        return td_plan(
            known.graph, self.maps, q.day, known.first_slot_s, known.slot_s, q.origin, q.t0, q.dest
        )

    def rank(self, states: States, known: Known, k: int) -> None:
        return None


@dataclass(frozen=True)
class RecordedDriver:
    """The experienced driver's own route, as recorded by GPS (``routes``: one per query)."""

    routes: list[np.ndarray]
    method: str = DRIVER
    uses_truth: bool = True  # it is the very trip scored
    plans: str = COMPILED

    @property
    def name(self) -> str:
        return self.method

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        if len(queries) != len(self.routes):
            raise ValueError(f"{len(self.routes)} recorded routes for {len(queries)} queries")
        return self.routes

    def rank(self, states: States, known: Known, k: int) -> None:
        return None


@dataclass(frozen=True)
class VINRouter:
    """Routes read off a trained VIN step by step, re-planned every slot (``vin.route``); its
    ranking is the order of its Q values. Its inputs are made from the ``Known`` it is handed
    through the transform fitted at training (``inputs``); an information ceiling
    (``own_current``: the current maps it was trained on instead of the last slot's) reads the
    departure slot's own trips or the truth."""

    method: str
    name: str
    model: nn.Module
    cfg: VINConfig
    inputs: InputFit
    forecast: str | None  # the predicted map's forecaster (a DoubleVIN)
    own_current: np.ndarray | None = None  # [day, slot, 8, R, C] a ceiling's current maps
    plans: str = TORCH

    @property
    def uses_truth(self) -> bool:
        return self.own_current is not None

    def rewards(self, known: Known) -> RewardMaps:
        """Return the model's inputs on ``known`` (made once per ``Known``)."""
        return known.memo(
            ("vin-inputs", self.name),
            lambda: reward_maps(
                known, self.cfg, self.inputs, forecast=self.forecast, current_raw=self.own_current
            ),
        )

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        q = queries
        typical = known.memo("typical", lambda: direction_medians(known.current))
        r = plan_routes(
            self.model,
            self.rewards(known),
            known.current,
            q.day,
            q.t0,
            q.origin,
            q.dest,
            slot_s=known.slot_s,
            first_slot_s=known.first_slot_s,
            typical=typical,
        )
        return [np.asarray(p, dtype=np.int64) for p in r.nodes]

    def rank(self, states: States, known: Known, k: int) -> np.ndarray:
        s, inputs = states, self.rewards(known)
        return top_actions(self.model, inputs, s.day, s.slot, s.row, s.col, s.dest, k=k)


@dataclass(frozen=True)
class MaxEntRouter:
    """MaxEnt IRL (Ziebart et al. 2008): the cheapest route under the costs its model learned
    from the departure slot's current map (planned once at departure, no re-planning); its
    ranking is move cost + cost to go on those costs."""

    name: str
    model: nn.Module
    method: str = MAXENT
    uses_truth: bool = False
    #: A compiled search on costs a torch model makes once per day of a ``Known`` (memo); the
    #: service makes them all when it loads, so its requests plan in compiled code only.
    plans: str = COMPILED

    def costs(self, known: Known, days: np.ndarray) -> np.ndarray:
        """Return the learned costs [day, slot, 8, R, C] of ``known``'s current maps, those of
        ``days`` made (each once per ``Known``; inf where not made yet and where there is no
        move). One array per ``Known``, filled day by day: a request costs no copy of it."""
        out, made = known.memo(
            ("maxent", self.name), lambda: (np.full(known.current.shape, np.inf), set())
        )
        for d in np.unique(days).tolist():
            if d not in made:  # two threads may both make a day: the same costs, no harm
                out[d] = maxent_costs(self.model, known, d)
                made.add(d)
        return out

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        return static_plan(known, self.costs(known, queries.day), queries)

    def rank(self, states: States, known: Known, k: int) -> np.ndarray:
        return static_rank(known, self.costs(known, states.day), states, k)


@dataclass(frozen=True)
class EdgePlannerRouter:
    """A learned planner on roads (``vin.edges``: MaxEnt IRL on edges or the double-rewarded
    graph VIN): the cheapest route on the turn costs it learned from the departure slot's
    current (and predicted) edge map; its ranking is turn cost + cost to go on them."""

    method: str
    name: str
    model: EdgeCost
    cfg: EdgeConfig
    uses_truth: bool = False
    #: A compiled search on costs made once per day of a ``Known`` (memo), as MaxEnt's.
    plans: str = COMPILED

    def costs(self, known: Known, days: np.ndarray) -> np.ndarray:
        """Return the learned turn costs [day, slot, T] of ``known``, those of ``days`` made
        (each once per ``Known``; inf where not made yet)."""
        shape = (*known.current.shape[:2], known.graph.n_edges)
        out, made = known.memo(("edges", self.name), lambda: (np.full(shape, np.inf), set()))
        x = known.memo(("edge-inputs", self.cfg), lambda: EdgeInputs(known, self.cfg))
        for d in np.unique(days).tolist():
            if d not in made:
                out[d] = turn_costs(self.model, x, d)
                made.add(d)
        return out

    def plan(self, queries: Queries, known: Known) -> list[np.ndarray]:
        g = known.memo("turn-graph", lambda: turn_graph(known.graph))
        return static_plan(known, self.costs(known, queries.day), queries, g)

    def rank(self, states: States, known: Known, k: int) -> np.ndarray:
        g = known.memo("turn-graph", lambda: turn_graph(known.graph))
        return static_rank(known, self.costs(known, states.day), states, k, g)


def edge_model_routers(s: Setting, *, maxent: bool) -> list[Router]:
    """Every trained road planner of the run (RUN/roads/models/<name>) of MaxEnt IRL's kind
    (``maxent``) or the VINs'; none on the grid."""
    if s.known.network != "roads":
        return []
    out: list[Router] = []
    for d in discover_edge_models(s.run):
        model, spec = load_edge_model(d)
        if (spec.kind == "maxent") == maxent:
            out.append(EdgePlannerRouter(spec.method, d.name, model, model.cfg))
    return out


def maxent_costs(model: nn.Module, known: Known, day: int) -> np.ndarray:
    """Return a MaxEnt model's costs [slot, 8, R, C] of day ``day``'s current maps of
    ``known`` (inf: no move)."""
    times = torch.from_numpy(known.current[day : day + 1].astype(np.float32))
    blank = torch.from_numpy((~np.isfinite(known.current_raw[day : day + 1])).astype(np.float32))
    return cost_maps(model, times, blank)[0]


def truth_maps(run: Run, maps: TrafficMaps) -> np.ndarray | None:
    """Return RUN's true maps on the days of ``maps`` (NaN: no true entry), or None."""
    if not run.has_truth:
        return None
    return TrafficMaps.load(run.truth_ttm).on_days(maps.day).astype(np.float64)


def scoring_maps(
    gps: np.ndarray, ttm: np.ndarray, truth: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Return (score, blocked): the maps the oracle plans on (inf where blocked) and the mask
    [day, slot, 8, R, C] of the moves TD scoring blocks (the module's rule).

    ``gps``: the filled GPS maps; ``ttm``: the raw GPS maps (NaN: no data); ``truth``: the true
    maps (NaN: no true entry), or None.
    """
    if truth is None:
        blocked = np.broadcast_to(never_seen(ttm)[None, None], gps.shape)
        return np.where(blocked, np.inf, gps), blocked
    # The oracle plans on the truth alone: a cell the truth blocks is no shortcut for it
    # (GPS lines cut across blocked cells; their filled entries are optimistic).
    covered = np.isfinite(truth).any(axis=(1, 2, 3, 4))  # days the truth has
    blocked = ~np.isfinite(truth) & covered[:, None, None, None, None]
    return np.where(np.isfinite(truth), truth, np.inf), blocked


# --- the registry -----------------------------------------------------------------------------

RouterFactory = Callable[[Setting], list[Router]]


def oracle_routers(s: Setting) -> list[Router]:
    """The time-dependent oracle on the maps trips meet."""
    return [] if s.score is None else [TimeDependentOracle(s.score)]


def driver_routers(s: Setting) -> list[Router]:
    """The drivers' recorded routes."""
    return [RecordedDriver(s.recorded)] if s.recorded else []


def dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on the current map: the last complete slot's (what the VIN's current map has)."""
    return [CurrentDijkstra()]


def forecast_dijkstra_methods(known: Known) -> dict[str, str]:
    """Return the Dijkstra method planning on each forecast of ``known`` (forecast -> method):
    ``dijkstra-predicted`` on the LSTM's; on roads every edge forecast, as
    ``dijkstra-<forecast>`` (the LSTM's keeping its name), so that a learned planner can be
    compared with Dijkstra on the forecast it was given."""
    if known.split != "days":
        return {}
    out = {PREDICTED_BY: "dijkstra-predicted"} if PREDICTED_BY in known.forecasts else {}
    if known.network == "roads":
        out |= {f: f"dijkstra-{f}" for f in sorted(known.forecasts) if f != PREDICTED_BY}
    return out


def fading_dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on the current map fading into the HA forecast (``FadingDijkstra``): on roads,
    under the split of days, where the run has the HA edge forecast."""
    k = s.known
    ok = k.network == "roads" and k.split == "days" and FADE_INTO in k.forecasts
    return [FadingDijkstra()] if ok else []


def predicted_dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on a forecast of the departure slot (``forecast_dijkstra_methods``)."""
    return [ForecastDijkstra(f, m) for f, m in forecast_dijkstra_methods(s.known).items()]


def true_map_dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on the true map of the departure slot: the headroom the GPS map costs."""
    if not s.has_truth or s.score is None:
        return []
    return [HindsightDijkstra("dijkstra-true-map", s.score)]


def true_last_slot_dijkstra_routers(s: Setting) -> list[Router]:
    """Dijkstra on the last complete slot's true map: what ``cabbie train --current true``
    gives a VIN (its information ceiling's baseline). A move the truth blocks stays blocked
    (``fill_blanks`` would time it); slot 0, which has no last slot, is filled as the GPS maps
    are."""
    if not s.has_truth or s.score is None:
        return []
    last = np.full(s.score.shape, np.nan)
    last[:, 1:] = s.score[:, :-1]
    filled = np.where(np.isinf(last), np.inf, s.known.filled(last))
    return [HindsightDijkstra(TRUE_LAST, filled)]


def maxent_routers(s: Setting) -> list[Router]:
    """Every trained MaxEnt IRL baseline of the run (RUN/maxent/<name>; on roads
    RUN/roads/models/maxent-irl*); none if untrained."""
    if s.known.network != "grid":
        return edge_model_routers(s, maxent=True)
    return [MaxEntRouter(name, m) for name, m in trained_models(s.run, s.known.split).items()]


def vin_routers(s: Setting) -> list[Router]:
    """Every trained VIN of the run (RUN/vin/<name>), seeds grouped by method."""
    out: list[Router] = []
    maps: TrafficMaps | None = None
    if s.known.network != "grid":
        return edge_model_routers(s, maxent=False)
    for method, dirs in discover_vins(s.run).items():
        for d in dirs:
            model, info = load_vin(d)
            cfg = VINConfig(**info["vin"])
            forecast = str(info["forecast"]) if info["kind"] == "double" else None
            own = None
            if cfg.current != "last":
                maps = maps or TrafficMaps.load(s.run.ttm)
                own = current_maps(s.run, maps, cfg.current)
            inputs = load_inputs(d, cfg)
            if inputs is None:  # trained before inputs.npz: the same fit, made again
                inputs = load_vin_data(s.run, None, split=s.known.split, cfg=cfg)[4]
            out.append(VINRouter(method, d.name, model, cfg, inputs, forecast, own))
    return out


#: Every router the evaluation scores, in report order: name -> factory.
ROUTERS: dict[str, RouterFactory] = {
    ORACLE: oracle_routers,
    DRIVER: driver_routers,
    "dijkstra": dijkstra_routers,
    "dijkstra-predicted": predicted_dijkstra_routers,
    "dijkstra-fade": fading_dijkstra_routers,
    "dijkstra-true-map": true_map_dijkstra_routers,
    TRUE_LAST: true_last_slot_dijkstra_routers,
    MAXENT: maxent_routers,
    "vin": vin_routers,
}


def make_routers(setting: Setting) -> list[Router]:
    """Return the routers of every factory in ``ROUTERS``, in its order."""
    return [r for factory in ROUTERS.values() for r in factory(setting)]
