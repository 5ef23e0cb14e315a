"""The closed loop's simulation: one (strategy, share, seed, day) window through libsumo.

The scenario's day is replayed (``LoopDay``: its background vehicles on their equilibrium
routes, its fares on fixed free-flow routes, its incidents) over a window of the morning
(:class:`Window`: departures from ``start_s`` to ``end_s`` are measured, the simulation runs on
to ``stop_s`` so they can arrive). The *chosen* vehicles, a share of the background vehicles
departing in the window, are routed by one strategy; everyone else drives as before:

- ``equilibrium``: they keep their equilibrium routes (the scenario as replayed);
- ``free-flow``: the fastest road path on free-flow times, fixed at departure;
- ``sumo``: SUMO's own routing on current travel times (``vehicle.rerouteTraveltime`` at
  departure, ``simulation.findRoute`` + ``vehicle.setRoute`` from the next edge on at every
  slot), the edges' weights the mean of their current travel times over the last 5 min;
- a cabbie router on the grid (:mod:`loop_planners`): a grid route at departure and again at
  every slot boundary, on the loop's own current map, made a road route by
  :func:`loop_routes.corridor_route` on the last slot's edge times;
- a cabbie router on roads (:mod:`loop_roads`, ``LoopDay.roads``): a road route, driven as
  planned, made on what SUMO's routing sees (the edges' last 5 minutes) at the same times:
  in the minute before a vehicle departs (after the sample SUMO's weights are set from) and
  from its next edge every ``LoopDay.replan_s``; on roads SUMO's own routing re-routes at that
  cadence too (on the grid at every slot boundary, as before).

Edge travel times are sampled every ``SAMPLE_S`` (``edge.getTraveltime`` where a vehicle is
on the edge; its free-flow time where none is); their mean over a slot is that slot's measured
tt[edge], the one input of the loop's current map (:func:`loop_planners.loop_map`).
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, cast

import libsumo
import numpy as np
import numpy.typing as npt

from cabbie.simulate.sumo.config import SumoConfig
from cabbie.simulate.sumo.day import MESO_HEADWAYS
from cabbie.simulate.sumo.demand import DayFactors
from cabbie.simulate.sumo.loop_routes import RoadGraph, corridor, corridor_route, fastest_route
from cabbie.simulate.sumo.roads import Network

FloatArray = npt.NDArray[np.float64]
#: Seconds between samples of the edges' travel times.
SAMPLE_S = 60
#: SUMO's own routing averages the samples of this many seconds (its "current" times).
CURRENT_S = 300
EQUILIBRIUM, FREE_FLOW, SUMO = "equilibrium", "free-flow", "sumo"
#: The strategies that are not cabbie routers, in report order.
BASELINES = (SUMO, EQUILIBRIUM, FREE_FLOW)

#: plan(slot, tt_last[edge], origin cells, dest cells, t0 s) -> one grid route (nodes) each.
GridPlanner = Callable[[int, FloatArray, np.ndarray, np.ndarray, np.ndarray], list[np.ndarray]]


class RoadRoute(NamedTuple):
    """A road route as driven: the loop net's edge indices, and how many turns SUMO has no
    connection for had to be repaired (:func:`loop_roads.repair`)."""

    edges: list[int]
    repairs: int


#: plan(slot, tt_recent[edge], from edges, to edges, t0 s) -> per trip its road route from the
#: from-edge to the to-edge (edge indices of the loop's net), or None (no route found).
EdgePlanner = Callable[
    [int, FloatArray, np.ndarray, np.ndarray, np.ndarray], list[RoadRoute | None]
]


@dataclass(frozen=True)
class Window:
    """What is simulated of a day (seconds after local midnight): from ``begin_s``; chosen
    trips depart in [``start_s``, ``end_s``); the simulation stops at ``stop_s``."""

    begin_s: float
    start_s: float
    end_s: float
    stop_s: float


@dataclass(frozen=True)
class LoopDay:
    """One (day, seed) to simulate: the net, its graph, the route files, the incidents, and
    the background vehicles departing in the window (``candidates``, their origin and
    destination edges)."""

    cfg: SumoConfig
    net_file: Path
    net: Network
    graph: RoadGraph
    routes: tuple[Path, ...]
    factors: DayFactors
    window: Window
    candidates: tuple[str, ...]
    depart: FloatArray  # their scheduled departures
    origin: npt.NDArray[np.int64]
    dest: npt.NDArray[np.int64]
    seed: int
    roads: bool = False  # cabbie routers plan on the road graph (an EdgePlanner)
    replan_s: float = 0.0  # on roads: the re-planning cadence of SUMO's and cabbie's routes


@dataclass
class LoopResult:
    """The chosen trips' departure and arrival (s; NaN: did not depart / arrive by the stop),
    how often a cabbie road route stayed in its corridor (else the penalised fallback), the
    length of those routes and the part of it in the corridor, and the costs."""

    vehicles: list[str]
    depart: FloatArray
    arrive: FloatArray
    corridor: int = 0
    fallback: int = 0
    route_m: float = 0.0
    inside_m: float = 0.0
    # on roads: routes set as planned, set after repairs (their repairs), no route found
    planned: int = 0
    repaired: int = 0
    repairs: int = 0
    unplanned: int = 0
    teleports: int = 0
    vehicle_seconds: float = 0.0
    wall_s: float = 0.0
    plan_s: float = 0.0


def simulate_loop(
    day: LoopDay,
    strategy: str,
    chosen: list[str],
    planner: GridPlanner | EdgePlanner | None = None,
) -> LoopResult:
    """Run the window with the ``chosen`` vehicles routed by ``strategy`` (see the module;
    ``planner`` for a cabbie router); return their times."""
    t0 = time.perf_counter()
    w, cfg = day.window, day.cfg
    args = [
        "sumo", "-n", str(day.net_file), "-r", ",".join(str(r) for r in day.routes),
        "--begin", f"{w.begin_s:.0f}", "--end", f"{w.stop_s:.0f}", "--seed", str(day.seed),
        "--no-step-log", "--no-warnings", "--ignore-route-errors", "--duration-log.disable",
        "--time-to-teleport", "300",
    ]  # fmt: skip
    if not cfg.micro:
        args += ["--mesosim", "--meso-junction-control", *MESO_HEADWAYS]
    libsumo.start(args)
    try:
        sim = _Loop(day, strategy, chosen, planner)
        sim.run()
    finally:
        libsumo.close()
    sim.result.wall_s = time.perf_counter() - t0
    return sim.result


@dataclass
class _Edges:
    """The sampled edge travel times: the slot so far, the last complete slot, the last 5 min."""

    free: FloatArray
    total: FloatArray = field(init=False)
    count: FloatArray = field(init=False)
    last: FloatArray = field(init=False)
    recent: deque[FloatArray] = field(init=False)

    def __post_init__(self) -> None:
        self.total, self.count = np.zeros_like(self.free), np.zeros_like(self.free)
        self.last = self.free.copy()
        self.recent = deque(maxlen=CURRENT_S // SAMPLE_S)

    def sample(self, edges: tuple[str, ...]) -> None:
        """Add the edges' current travel times (free flow where empty)."""
        now = np.array([libsumo.edge.getTraveltime(e) for e in edges])
        busy = np.array([libsumo.edge.getLastStepVehicleNumber(e) > 0 for e in edges])
        now = np.where(busy & np.isfinite(now) & (now > 0), now, self.free)
        self.total += np.where(busy, now, 0.0)
        self.count += busy
        self.recent.append(now)

    def close_slot(self) -> None:
        """Make the slot's mean the last complete slot's tt[edge]; start the next slot."""
        self.last = np.where(self.count > 0, self.total / np.maximum(self.count, 1), self.free)
        self.total[:], self.count[:] = 0.0, 0.0

    def current(self) -> FloatArray:
        """Return the mean of the last ``CURRENT_S`` seconds' samples."""
        return np.mean(np.stack(self.recent), axis=0) if self.recent else self.free


class _Loop:
    """A running window (one libsumo connection)."""

    def __init__(
        self,
        day: LoopDay,
        strategy: str,
        chosen: list[str],
        planner: GridPlanner | EdgePlanner | None,
    ) -> None:
        self.day, self.strategy = day, strategy
        # One of the two kinds, by the day's network (a callable's type cannot be told apart).
        self.planner = cast(GridPlanner | None, None if day.roads else planner)
        self.edge_planner = cast(EdgePlanner | None, planner if day.roads else None)
        self.index = {v: i for i, v in enumerate(chosen)}
        pos = {v: i for i, v in enumerate(day.candidates)}
        self.origin = np.array([day.origin[pos[v]] for v in chosen], dtype=np.int64)
        self.dest = np.array([day.dest[pos[v]] for v in chosen], dtype=np.int64)
        n = len(chosen)
        self.result = LoopResult(chosen, np.full(n, np.nan), np.full(n, np.nan))
        self.edges = _Edges(day.net.free_time.copy())
        self.edge_index = {e: i for i, e in enumerate(day.net.edges)}
        self.active: set[str] = set()
        self.plans: dict[str, np.ndarray] = {}  # vehicle -> grid route (the latest)
        self.road_plans: dict[str, list[int]] = {}  # vehicle -> road route from its origin
        self.scheduled = np.array([day.depart[pos[v]] for v in chosen], dtype=np.float64)
        self.events = sorted(
            [(i.start, i.edge, day.cfg.incident_speed) for i in day.factors.incidents]
            + [(i.end, i.edge, -1.0) for i in day.factors.incidents]
        )
        self.speed = dict(zip(day.net.edges, day.net.speed, strict=True))

    def run(self) -> None:
        """Step from begin to stop (see the module)."""
        w = self.day.window
        for step in range(1, int(w.stop_s - w.begin_s) + 1):
            libsumo.simulationStep()
            self._step(w.begin_s + step, step)

    def _step(self, t: float, step: int) -> None:
        """Do second ``t``'s bookkeeping (the ``step``-th of the window): incidents,
        arrivals, edge samples (SUMO's weights, cabbie's departures on roads), slot ends, the
        re-routing due at ``t``, departures, teleports."""
        self.incidents(t)
        for v in libsumo.simulation.getArrivedIDList():
            if v in self.active:
                self.active.discard(v)
                self.result.arrive[self.index[v]] = t
        cabbie = self.strategy not in BASELINES
        if step % SAMPLE_S == 0:
            self.edges.sample(self.day.net.edges)
            if self.strategy == SUMO:
                self.set_weights(self.edges.current())
            if cabbie and self.day.roads:
                self.plan_departures(t)
        w, slot_s = self.day.window, self.day.cfg.slot_s
        slot_end = (t - self.day.cfg.hours[0] * 3600) % slot_s == 0
        if slot_end:
            self.edges.close_slot()
        # Re-routing: on the grid at every slot boundary, on roads every ``replan_s``.
        every = (t - w.start_s) % self.day.replan_s == 0 if self.day.roads else slot_end
        if every and w.start_s <= t < w.stop_s:
            if cabbie and self.day.roads:
                self.replan_roads(t)
            elif cabbie:
                self.replan(t, int((t - self.day.cfg.hours[0] * 3600) // slot_s))
            elif self.strategy == SUMO:
                for v in self.active:
                    self.reroute_ahead(v, t)
        for v in libsumo.simulation.getDepartedIDList():
            if v in self.index:
                self.departed(v, t)
        self.result.teleports += libsumo.simulation.getStartingTeleportNumber()
        self.result.vehicle_seconds += libsumo.vehicle.getIDCount()

    def road_plan(self, t: float, src: np.ndarray, dst: np.ndarray) -> list[RoadRoute | None]:
        """Return the road planner's routes src -> dst (net edges) on the last 5 minutes."""
        planner = self.edge_planner
        assert planner is not None
        h0, slot_s = self.day.cfg.hours[0] * 3600, self.day.cfg.slot_s
        tic = time.perf_counter()
        slot = int((t - h0) // slot_s)
        routes = planner(slot, self.edges.current(), src, dst, np.full(len(src), t))
        self.result.plan_s += time.perf_counter() - tic
        for r in routes:
            self.result.unplanned += r is None
            if r is not None:
                self.result.planned += r.repairs == 0
                self.result.repaired += r.repairs > 0
                self.result.repairs += r.repairs
                self.result.route_m += float(self.day.net.length[r.edges].sum())
        return routes

    def plan_departures(self, t: float) -> None:
        """Plan the road routes of the chosen vehicles due to depart before the next sample
        (and of those due before that still waiting to enter), from their origin edges."""
        due = [
            v
            for v, i in self.index.items()
            if np.isnan(self.result.depart[i])
            and v not in self.road_plans
            and self.scheduled[i] < t + SAMPLE_S
        ]
        if not due:
            return
        idx = np.array([self.index[v] for v in due])
        for v, r in zip(due, self.road_plan(t, self.origin[idx], self.dest[idx]), strict=True):
            self.road_plans[v] = [] if r is None else r.edges  # planned once

    def replan_roads(self, t: float) -> None:
        """Re-plan every chosen vehicle on the road from its next edge (the current one kept:
        a mesoscopic vehicle is already queued for the next)."""
        moving: list[tuple[str, int, list[str]]] = []
        for v in self.active:
            route, k = libsumo.vehicle.getRoute(v), libsumo.vehicle.getRouteIndex(v)
            if k >= 0 and k + 2 < len(route) and route[k + 1] in self.edge_index:
                moving.append((v, self.edge_index[route[k + 1]], list(route)))
        if not moving:
            return
        src = np.array([m[1] for m in moving], dtype=np.int64)
        dst = np.array([self.dest[self.index[m[0]]] for m in moving], dtype=np.int64)
        for (v, _, route), r in zip(moving, self.road_plan(t, src, dst), strict=True):
            if r is not None:
                self.set_route(v, r.edges, keep=1, current=route)

    def incidents(self, t: float) -> None:
        """Close or reopen the incidents' edges that start or end by ``t``."""
        while self.events and self.events[0][0] <= t:
            _, edge, speed = self.events.pop(0)
            libsumo.edge.setMaxSpeed(edge, speed if speed > 0 else float(self.speed[edge]))

    def set_weights(self, tt: FloatArray) -> None:
        """Make ``tt`` SUMO's global edge weights (what its own routing plans on)."""
        for e, value in zip(self.day.net.edges, tt, strict=True):
            libsumo.edge.adaptTraveltime(e, float(value), 0.0, 1e9)

    def departed(self, v: str, t: float) -> None:
        """Route chosen vehicle ``v`` as it enters the net."""
        i = self.index[v]
        self.result.depart[i] = t
        self.active.add(v)
        if self.strategy == SUMO:
            with contextlib.suppress(libsumo.TraCIException):
                libsumo.vehicle.rerouteTraveltime(v, False)
        elif self.strategy == FREE_FLOW:
            self.set_route(v, fastest_route(self.day.graph, self.edges.free, self.origin[i],
                                            self.dest[i]), keep=0)  # fmt: skip
        elif self.day.roads and self.road_plans.get(v):
            self.set_route(v, self.road_plans[v], keep=0)
        elif self.strategy != EQUILIBRIUM and v in self.plans:
            self.follow(v, self.plans[v], int(self.origin[i]), keep=0)

    def replan(self, t: float, slot: int) -> None:
        """Plan grid routes, at slot boundary ``t``, for every chosen vehicle on the road (from
        the end of its next edge) and every one departing before the next boundary."""
        assert self.planner is not None
        soon = t + self.day.cfg.slot_s
        upcoming = [
            v
            for v, i in self.index.items()
            if np.isnan(self.result.depart[i]) and self.scheduled[i] < soon
        ]
        moving: list[tuple[str, int, list[str]]] = []
        for v in self.active:
            route, k = libsumo.vehicle.getRoute(v), libsumo.vehicle.getRouteIndex(v)
            if k >= 0 and k + 2 < len(route):
                moving.append((v, self.edge_index.get(route[k + 1], -1), list(route)))
        vehicles = upcoming + [m[0] for m in moving]
        src = np.array(
            [self.origin[self.index[v]] for v in upcoming] + [m[1] for m in moving],
            dtype=np.int64,
        )
        dst = np.array([self.dest[self.index[v]] for v in vehicles], dtype=np.int64)
        g = self.day.graph
        ok = (src >= 0) & (g.cell_of_end[np.maximum(src, 0)] >= 0) & (g.cell_of_end[dst] >= 0)
        if not ok.any():
            return
        tic = time.perf_counter()
        sel = np.flatnonzero(ok)
        cells = self.planner(
            slot,
            self.edges.last,
            g.cell_of_end[src[sel]],
            g.cell_of_end[dst[sel]],
            np.full(len(sel), t, dtype=np.float64),
        )
        self.result.plan_s += time.perf_counter() - tic
        for j, path in zip(sel, cells, strict=True):
            self.plans[vehicles[j]] = path
        for v, nxt, route in moving:
            if v in self.plans and nxt >= 0:
                self.follow(v, self.plans[v], nxt, keep=1, current=route)

    def follow(
        self, v: str, cells: np.ndarray, src: int, *, keep: int, current: list[str] | None = None
    ) -> None:
        """Give ``v`` the road route of grid route ``cells`` from edge ``src`` on."""
        g, length = self.day.graph, self.day.net.length
        path, inside = corridor_route(g, self.edges.last, cells, src, int(self.dest[self.index[v]]))
        if path is None:
            return
        self.result.corridor += inside
        self.result.fallback += not inside
        self.result.route_m += float(length[path].sum())
        self.result.inside_m += float(length[path][corridor(g, cells)[path]].sum())
        self.set_route(v, path, keep=keep, current=current)

    def set_route(
        self, v: str, path: list[int] | None, *, keep: int, current: list[str] | None = None
    ) -> None:
        """Set ``v``'s route to edges ``path``; ``keep`` = 1: after its current edge (``path``
        starts at its next one, which a mesoscopic vehicle is already queued for)."""
        if path is None:
            return
        edges = [self.day.net.edges[e] for e in path]
        if keep:
            assert current is not None
            k = libsumo.vehicle.getRouteIndex(v)
            edges = [current[k], *edges]
        with contextlib.suppress(libsumo.TraCIException):
            libsumo.vehicle.setRoute(v, edges)

    def reroute_ahead(self, v: str, t: float) -> None:
        """SUMO's own re-route of ``v`` on the global weights, from its next edge on."""
        route, k = libsumo.vehicle.getRoute(v), libsumo.vehicle.getRouteIndex(v)
        if k < 0 or k + 2 >= len(route):
            return
        with contextlib.suppress(libsumo.TraCIException):
            found = libsumo.simulation.findRoute(route[k + 1], route[-1], "DEFAULT_VEHTYPE", t)
            if len(found.edges) >= 2 and tuple(found.edges) != route[k + 1 :]:
                libsumo.vehicle.setRoute(v, [route[k], *found.edges])
