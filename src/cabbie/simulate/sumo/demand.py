"""Background traffic: time-varying OD, its equilibrium routes, the daily replay, incidents.

- OD: a share ``cfg.morning_share`` of the day's trips goes *inbound* (an edge in the outer
  zone, beyond 60% of the net's radius, to one in the centre, within 35%) around 08:30 (sd 27
  min), ``cfg.evening_share`` outbound around 18:00 (sd 30 min), the rest between any two edges
  at a uniform time, all over the weekday (08-20); simulated hours (``cfg.hours``) are a cut
  of it: the trips outside them are dropped.
- Equilibrium, once per day type (weekdays: one): ``marouter`` (SUMO's macroscopic assignment,
  stochastic user equilibrium, half-hour intervals, up to 3 routes per trip) routes a template
  day of 1.3 x the average demand; its per-interval edge times are also the taxis' knowledge
  before the first day.
- Replay: each day keeps every template trip with probability level / 1.3 (level lognormal,
  sd ``cfg.demand_sd``), shifts the peak trips by the day's shift (normal, sd
  ``cfg.shift_sd_h``) and every trip by N(0, 5 min), and draws its route from its equilibrium
  routes by their probabilities. Background vehicles keep that route (they do not re-route).
- Incidents: Poisson(``cfg.incidents_per_day``) a day, each on one edge (an arterial where the
  net has multi-lane edges, by length) from a uniform time for 20-60 min, during which the
  edge's speed limit is ``cfg.incident_speed`` (a lane closure's capacity drop: queues spill
  back); nothing before the day tells where or when.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cabbie.simulate.sumo.config import SumoConfig
from cabbie.simulate.sumo.roads import Network
from cabbie.simulate.sumo.tools import run_tool

#: The template day holds this many times the average demand, so a day can be thinned to it.
HEADROOM = 1.3
MORNING_H, MORNING_SD_H = 8.5, 0.45
EVENING_H, EVENING_SD_H = 18.0, 0.5
#: The weekday the OD pattern spans; ``--hours`` simulates a cut of it.
WEEKDAY_HOURS = (8.0, 20.0)
INNER, OUTER = 0.35, 0.6  # zone limits, shares of the net's largest radius
ASSIGN_INTERVAL_S = 1800

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Trips:
    """Trips from edge to edge: departure (s after local midnight), edge indices, kind
    (0 uniform, 1 morning inbound, 2 evening outbound)."""

    depart: FloatArray
    origin: IntArray
    dest: IntArray
    kind: npt.NDArray[np.int8]

    def __len__(self) -> int:
        return len(self.depart)


@dataclass(frozen=True)
class Equilibrium:
    """The template day's trips, each with its routes (space-separated edges) and their
    probabilities, and the assignment's edge times tt[slot, edge]."""

    trips: Trips
    routes: list[list[str]]
    probs: list[FloatArray]
    tt: FloatArray


@dataclass(frozen=True)
class Incident:
    """An edge's speed limit dropped to ``cfg.incident_speed`` from ``start`` to ``end`` (s)."""

    edge: str
    start: float
    end: float


@dataclass(frozen=True)
class DayFactors:
    """What makes one day differ from the template: demand level, peak shift, incidents."""

    level: float
    shift_h: float
    incidents: tuple[Incident, ...]


def od_trips(
    n: int,
    cfg: SumoConfig,
    net: Network,
    rng: np.random.Generator,
    *,
    shift_h: float = 0.0,
    peaks: tuple[float, float] | None = None,
) -> Trips:
    """Return ``n`` trips of the weekday OD pattern (see the module), peaks shifted by
    ``shift_h``; ``peaks``: the morning and evening shares (default the config's)."""
    r = net.radius / max(float(net.radius.max()), 1e-9)
    every = np.arange(len(net.edges))
    inner = every[r < INNER] if np.any(r < INNER) else every
    outer = every[r > OUTER] if np.any(r > OUTER) else every
    morning, evening = peaks or (cfg.morning_share, cfg.evening_share)
    n_m, n_e = round(morning * n), round(evening * n)
    n_u = n - n_m - n_e
    day0, day1 = weekday_span(cfg)
    depart = np.concatenate(
        [
            rng.uniform(day0, day1, n_u),
            rng.normal((MORNING_H + shift_h) * 3600, MORNING_SD_H * 3600, n_m),
            rng.normal((EVENING_H + shift_h) * 3600, EVENING_SD_H * 3600, n_e),
        ]
    )
    origin = np.concatenate(
        [rng.choice(every, n_u), rng.choice(outer, n_m), rng.choice(inner, n_e)]
    )
    dest = np.concatenate([rng.choice(every, n_u), rng.choice(inner, n_m), rng.choice(outer, n_e)])
    dest = np.where(dest == origin, (dest + 1) % len(every), dest)
    kind = np.repeat(np.array([0, 1, 2], dtype=np.int8), [n_u, n_m, n_e])
    depart = np.clip(depart, day0, day1 - 1.0)
    # The simulated hours are a cut of the whole weekday: a trip outside them is not simulated
    # (clipping it to the window's end would send the evening peak off in the last minute).
    inside = (depart >= cfg.begin_s) & (depart < cfg.end_s)
    order = np.flatnonzero(inside)[np.argsort(depart[inside], kind="stable")]
    return Trips(depart[order], origin[order], dest[order], kind[order])


def weekday_span(cfg: SumoConfig) -> tuple[float, float]:
    """Return the whole weekday the demand is drawn over (seconds after local midnight): 08-20
    with the warm-up before it, or the simulated hours where they reach further."""
    return (
        min(cfg.begin_s, max(0.0, WEEKDAY_HOURS[0] * 3600 - cfg.warmup_s)),
        max(cfg.end_s, WEEKDAY_HOURS[1] * 3600),
    )


def equilibrium(
    cfg: SumoConfig, net_file: Path, net: Network, folder: Path, rng: np.random.Generator
) -> Equilibrium:
    """Route a template weekday to marouter's stochastic user equilibrium (see the module)."""
    folder.mkdir(parents=True, exist_ok=True)
    trips = od_trips(round(HEADROOM * cfg.background_per_day), cfg, net, rng)
    demand, routes, load = (
        folder / "template.trips.xml",
        folder / "equilibrium.rou.xml",
        folder / "load.xml",
    )
    with demand.open("w") as f:
        f.write("<routes>\n")
        for i in range(len(trips)):
            f.write(
                f'  <trip id="t{i}" depart="{trips.depart[i]:.0f}" '
                f'from="{net.edges[trips.origin[i]]}" to="{net.edges[trips.dest[i]]}"/>\n'
            )
        f.write("</routes>\n")
    run_tool(
        "marouter",
        "-n", str(net_file),
        "-r", str(demand),
        "-o", str(routes),
        "--netload-output", str(load),
        "--assignment-method", "SUE",
        "--aggregation-interval", str(ASSIGN_INTERVAL_S),
        "--max-alternatives", "3",
        "--ignore-errors",
        "--no-warnings",
    )  # fmt: skip
    alts, probs = read_routes(routes, len(trips))
    return Equilibrium(trips, alts, probs, read_load(load, net, cfg))


def read_routes(path: Path, n: int) -> tuple[list[list[str]], list[FloatArray]]:
    """Return each template trip's routes and probabilities from marouter's output (trips it
    could not route get none)."""
    routes: list[list[str]] = [[] for _ in range(n)]
    probs: list[list[float]] = [[] for _ in range(n)]
    for _, el in ET.iterparse(path, events=("end",)):
        if el.tag != "vehicle":
            continue
        i = int(el.get("id", "t-1")[1:])
        for r in el.iter("route"):
            routes[i].append(r.get("edges", ""))
            probs[i].append(float(r.get("probability", "1")))
        el.clear()
    return routes, [np.asarray(p) / max(sum(p), 1e-12) for p in probs]


def read_load(path: Path, net: Network, cfg: SumoConfig) -> FloatArray:
    """Return tt[slot, edge] from marouter's netload output (the interval holding each slot's
    middle; free-flow where it has none)."""
    index = {e: i for i, e in enumerate(net.edges)}
    mids = cfg.hours[0] * 3600 + (np.arange(cfg.n_slots) + 0.5) * cfg.slot_s
    tt = np.tile(net.free_time, (cfg.n_slots, 1))
    begin, end = 0.0, 0.0
    for _, el in ET.iterparse(path, events=("start",)):
        if el.tag == "interval":
            begin, end = float(el.get("begin", "0")), float(el.get("end", "0"))
        elif el.tag == "edge" and el.get("id") in index and el.get("traveltime"):
            slots = np.flatnonzero((mids >= begin) & (mids < end))
            tt[slots, index[el.get("id", "")]] = float(el.get("traveltime", "0"))
    return tt


def day_factors(cfg: SumoConfig, net: Network, rng: np.random.Generator) -> DayFactors:
    """Return one day's demand level, peak shift and incidents (see the module)."""
    level = float(rng.lognormal(0.0, cfg.demand_sd))
    shift = float(rng.normal(0.0, cfg.shift_sd_h))
    multi = np.flatnonzero(net.lanes >= 2)
    pool = multi if len(multi) else np.arange(len(net.edges))
    p = net.length[pool] / net.length[pool].sum()
    incidents = []
    for _ in range(int(rng.poisson(cfg.incidents_per_day))):
        start = float(
            rng.uniform(
                cfg.hours[0] * 3600 + 1800, max(cfg.end_s - 3600, cfg.hours[0] * 3600 + 1801)
            )
        )
        incidents.append(
            Incident(net.edges[int(rng.choice(pool, p=p))], start, start + rng.uniform(1200, 3600))
        )
    return DayFactors(level, shift, tuple(incidents))


def replay(
    eq: Equilibrium, factors: DayFactors, cfg: SumoConfig, rng: np.random.Generator, path: Path
) -> int:
    """Write one day's background vehicles (routes drawn from the equilibrium, see the module)
    to ``path`` as a SUMO route file, sorted by departure; return how many."""
    t = eq.trips
    keep = rng.random(len(t)) < min(1.0, factors.level / HEADROOM)
    depart = (
        t.depart + np.where(t.kind > 0, factors.shift_h * 3600, 0.0) + rng.normal(0, 300, len(t))
    )
    depart = np.clip(depart, cfg.begin_s, cfg.end_s - 1.0)
    u = rng.random(len(t))
    rows = []
    for i in np.flatnonzero(keep):
        if not eq.routes[i]:
            continue
        k = min(int(np.searchsorted(np.cumsum(eq.probs[i]), u[i])), len(eq.routes[i]) - 1)
        rows.append((float(depart[i]), int(i), eq.routes[i][k]))
    rows.sort()
    with path.open("w") as f:
        f.write("<routes>\n")
        for dep, vid, edges in rows:
            f.write(f'  <vehicle id="b{vid}" depart="{dep:.0f}" departLane="best">')
            f.write(f'<route edges="{edges}"/></vehicle>\n')
        f.write("</routes>\n")
    return len(rows)
