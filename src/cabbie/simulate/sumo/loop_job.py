"""``cabbie loop``: the closed-loop sweep over strategies, shares, seeds and test days.

RUN/loop/days/<day>/s<seed>/   the (day, seed)'s route files: background (seed 0: the scenario's
                               own replay of that day; seed k: the same day's level, peak shift
                               and incidents, the background's departures, routes and the fares
                               drawn again), fares on fixed free-flow routes
RUN/loop/sims/<key>.json       one simulation's chosen trips and their times, with the
                               fingerprint of its settings and inputs (kept on a re-run)
RUN/loop/results.json          per strategy and share: trips, mean travel time, savings against
                               SUMO's own routing, the equilibrium and free flow, 95% intervals
RUN/loop/roads/                ``--network roads``: the same (sims/, results.json) with cabbie's
                               routers on the road graph (:mod:`loop_roads`), re-planned with
                               SUMO's routing every 5 minutes; results split by trip length
                               (free-flow time, ``LONG_S``) and by peak / off-peak departure

*Who is chosen*: a share P of the **background vehicles** departing in the window, a seeded
random permutation per (day, seed) of which each share takes the first P% (a larger share holds
the smaller one's trips). Background vehicles, not fares: they are 95% of the traffic, so their
share is the share of the traffic that follows the same advice (what the sweep asks), and each
has an equilibrium route to compare with; 50% of the fares would be 2.5% of the traffic. The
``equilibrium`` strategy changes no route, so it is simulated once per (day, seed) and each
share reads its own trips off it. On roads, candidates are the background vehicles whose first
and last edges are in RUN/roads (the net's largest strongly connected component), so every
strategy can route every chosen trip.
"""

from __future__ import annotations

import json
import math
import time
import xml.etree.ElementTree as ET
import xml.sax
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from cabbie.errors import CabbieError, shorten
from cabbie.evaluation.scoring import paired_bootstrap
from cabbie.maps import PEAK_HOURS
from cabbie.maxent.train import maxent_root
from cabbie.progress import Progress
from cabbie.run import (
    READ_ERRORS,
    Run,
    damaged,
    fingerprint,
    read_json,
    read_split,
    write_json,
)
from cabbie.simulate.sumo.config import SumoConfig
from cabbie.simulate.sumo.demand import (
    HEADROOM,
    Equilibrium,
    day_factors,
    od_trips,
    read_load,
    read_routes,
    replay,
)
from cabbie.simulate.sumo.files import SumoRun
from cabbie.simulate.sumo.fleet import fares
from cabbie.simulate.sumo.loop import (
    BASELINES,
    CURRENT_S,
    EQUILIBRIUM,
    SAMPLE_S,
    SUMO,
    EdgePlanner,
    GridPlanner,
    LoopDay,
    LoopResult,
    Window,
    simulate_loop,
)
from cabbie.simulate.sumo.loop_planners import grid_planner, loop_context, loop_routers
from cabbie.simulate.sumo.loop_roads import (
    RoadLink,
    road_known,
    road_link,
    road_planner,
    road_setting,
)
from cabbie.simulate.sumo.loop_routes import (
    CORRIDOR_SHARE,
    OUTSIDE_PENALTY,
    RoadGraph,
    fastest_route,
    read_graph,
)
from cabbie.simulate.sumo.network import SUMO_ERRORS, read_network
from cabbie.simulate.sumo.roads import Network
from cabbie.specs import NETWORKS

Say = Callable[[str], None]
MADE_BY = "cabbie loop"
SHARES = (1.0, 5.0, 20.0, 50.0)
#: Bump when a simulation's meaning changes (old results are then redone).
VERSION = 1
#: Bump when the road routes of cabbie's routers change (their simulations are then redone).
ROAD_PLANNER_VERSION = 3
#: On roads, a trip is long when its free-flow fastest time is at least this (s), or at least
#: the median trip's where that is shorter (a small net such as north SF has no 10-min trips).
LONG_S = 600.0
#: The default window (local hours) of each network: on roads past the morning peak (08-10),
#: so that off-peak departures are measured too.
WINDOWS = {"grid": "8-10", "roads": "8-11"}


@dataclass(frozen=True)
class LoopConfig:
    """The sweep: routers, shares (%), seeds, test days, and the window of the day (hours)."""

    routers: tuple[str, ...] = ("vin",)
    shares: tuple[float, ...] = SHARES
    seeds: int = 3
    days: int | None = None  # the first this many test days; None: all
    start_h: float = 8.0
    end_h: float = 10.0
    drain_h: float = 0.5  # simulated after the last measured departure
    network: str = "grid"  # NETWORKS: what cabbie's routers plan on

    def __post_init__(self) -> None:
        """Refuse a sweep no loop can run (CabbieError naming the option)."""
        if self.network not in NETWORKS:
            raise CabbieError(f"--network {self.network}: choose one of {', '.join(NETWORKS)}")
        for p in self.shares:
            if not (0 < p <= 100):
                raise CabbieError(f"--share {p:g}: need a percentage in (0, 100]")
        if not self.shares:
            raise CabbieError("--share: give at least one share")
        if not self.routers:
            raise CabbieError("--router: give at least one router")
        if self.seeds < 1:
            raise CabbieError(f"--seeds {self.seeds}: need at least 1")
        if self.days is not None and self.days < 1:
            raise CabbieError(f"--days {self.days}: need at least 1 test day")
        if not (self.start_h < self.end_h and self.drain_h >= 0):
            raise CabbieError(f"--window {self.start_h:g}-{self.end_h:g}: start before end")


def parse_days(text: str) -> int | None:
    """Return ``--days``: None for "test" (every test day), else the number of test days."""
    if text == "test":
        return None
    if not (text.isascii() and text.isdigit()):  # str.isdigit alone takes '²' and '٣'
        raise CabbieError(f"--days {text}: 'test' or a number of test days")
    if len(text) > 6:
        raise CabbieError(f"--days {text}: 'test' or a number of test days")
    return int(text)


def parse_window(text: str) -> dict[str, float]:
    """Return ``--window START-END`` (local hours) as LoopConfig's start_h and end_h."""
    try:
        start, end = (float(x) for x in text.split("-"))
    except ValueError:
        raise CabbieError(f"--window {text}: need START-END in hours, e.g. 8-10") from None
    return {"start_h": start, "end_h": end}


def run_loop(
    path: Path, cfg: LoopConfig, *, progress: Progress | None = None, say: Say = print
) -> dict[str, Any]:
    """Run the sweep on RUN (resuming the simulations done); write RUN/loop/results.json and
    return its content."""
    t0 = time.perf_counter()
    files, scfg = _scenario(path)
    run = Run(path)
    window = _window(scfg, cfg)
    n_days = len(scfg_days(files))
    split = read_split(run.split_path, n_days) if run.split_path.exists() else None
    if split is None or not split.test:
        raise CabbieError(f"{run.split_path}: no test days; train models on RUN first")
    days = list(split.test)[: cfg.days]
    roads = cfg.network == "roads"
    net_file = files.net_dir / "net.net.xml"
    remake = f"cabbie simulate sumo --out {files.root} --force"
    net = scenario_file(net_file, remake, read_network, net_file)
    ctx = loop_context(run)
    road = road_known(run) if roads else None
    link = road_link(road, net) if road is not None else None
    setting = road_setting(run, road) if road is not None else ctx.setting
    routers = loop_routers(setting, list(cfg.routers))
    graph = scenario_file(net_file, remake, read_graph, net_file, ctx.maps.grid, net)
    eq_dir = files.equilibrium_dir
    eq = scenario_file(eq_dir, remake, load_equilibrium, scfg, net, eq_dir)
    strategies = [*BASELINES, *routers]
    jobs = [(d, k, s, p) for d in days for k in range(cfg.seeds) for s in strategies
            for p in (cfg.shares if s != EQUILIBRIUM else (max(cfg.shares),))]  # fmt: skip
    base = {"version": VERSION, "sumo": scfg.settings(), "window": asdict(window),
            "sample_s": SAMPLE_S, "current_s": CURRENT_S, "corridor": CORRIDOR_SHARE,
            "penalty": OUTSIDE_PENALTY}  # fmt: skip
    if roads:
        base.update(network="roads", replan_s=CURRENT_S)
    out_dir = loop_dir(files.root, cfg.network)
    sims: dict[tuple[int, int, str, float], dict[str, Any]] = {}
    simulated, wall = 0, 0.0
    for d, k in sorted({(j[0], j[1]) for j in jobs}):
        day = loop_day(files, scfg, net, graph, eq, window, d, k, link=link)
        perm = np.random.default_rng([k, d, 11]).permutation(len(day.candidates))
        free = _free_times(day, perm[: _count(max(cfg.shares), len(perm))]) if roads else {}
        for _, _, s, p in [j for j in jobs if j[:2] == (d, k)]:
            chosen = [day.candidates[i] for i in np.sort(perm[: _count(p, len(perm))])]
            key = f"d{d:03d}-s{k}-{s}" + ("" if s == EQUILIBRIUM else f"-p{p:g}")
            out = out_dir / "sims" / f"{key}.json"
            inputs = [net_file, *(_router_inputs(run, s, roads) if s not in BASELINES else [])]
            mine = {} if s in BASELINES or not roads else {"planner": ROAD_PLANNER_VERSION}
            fp = fingerprint(
                {**base, **mine, "day": d, "seed": k, "strategy": s, "share": p}, *inputs
            )
            done = cached(out, fp)
            if done is None:
                planner: GridPlanner | EdgePlanner | None = None
                if s not in BASELINES and road is not None and link is not None:
                    planner = road_planner(road, routers[s], d, link, graph)
                elif s not in BASELINES:
                    planner = grid_planner(ctx, routers[s], d, net)
                result = simulate_loop(day, s, chosen, planner)
                done = _record(result, fp, len(day.candidates))
                if roads:
                    done["free_s"] = [free.get(v) for v in chosen]
                out.parent.mkdir(parents=True, exist_ok=True)
                write_json(out, done)
                simulated += 1
                wall += result.wall_s
                say(f"loop: {key}: {len(chosen)} trips in {result.wall_s:.0f} s")
            sims[(d, k, s, p)] = done
            if progress:
                progress("loop", len(sims), len(jobs))
    results = summarise(sims, cfg, days, list(routers), window)
    results.update(simulated=simulated, sim_wall_s=wall, seconds=time.perf_counter() - t0)
    results["gps_scale"] = ctx.gps_scale
    write_json(out_dir / "results.json", results)
    return results


def loop_dir(root: Path, network: str) -> Path:
    """Return where a sweep on ``network`` keeps its simulations and results."""
    return root / "loop" / ("roads" if network == "roads" else "")


def _free_times(day: LoopDay, pick: np.ndarray) -> dict[str, float]:
    """Return the free-flow fastest time (s, the first edge included) of candidates ``pick``."""
    g, free = day.graph, day.net.free_time
    m = csr_matrix((np.maximum(free[g.dst], 1e-6), (g.src, g.dst)), shape=(g.n_edges,) * 2)
    origins, inv = np.unique(day.origin[pick], return_inverse=True)
    out: dict[str, float] = {}
    for lo in range(0, len(origins), 256):  # a few hundred rows of [origin, edge] at a time
        rows = origins[lo : lo + 256]
        dist = dijkstra(m, indices=rows)
        for j in np.flatnonzero((inv >= lo) & (inv < lo + len(rows))):
            i = int(pick[j])
            t = float(dist[inv[j] - lo, day.dest[i]] + free[day.origin[i]])
            if math.isfinite(t):
                out[day.candidates[i]] = t
    return out


#: What a cached simulation (RUN/loop/sims/<key>.json) holds: one without all of it is redone.
_RECORD_KEYS = ("fingerprint", "vehicles", "depart", "arrive", "candidates")
#: What reading a damaged SUMO file raises (XML parsers', libsumo's).
_SCENARIO_ERRORS = (*READ_ERRORS, ET.ParseError, xml.sax.SAXException, *SUMO_ERRORS)
T = TypeVar("T")


def cached(path: Path, fp: str) -> dict[str, Any] | None:
    """Return the cached simulation at ``path`` if it was made with fingerprint ``fp`` and is
    whole; None (simulate it again) if it is missing, damaged, another shape or stale: a cache
    entry never stops the run that would redo it."""
    try:
        done = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(done, dict) or done.get("fingerprint") != fp:
        return None
    lists = [done.get(k) for k in ("vehicles", "depart", "arrive")]
    if any(k not in done for k in _RECORD_KEYS) or not all(isinstance(x, list) for x in lists):
        return None
    return done if len({len(x) for x in lists if isinstance(x, list)}) == 1 else None


def scenario_file(path: Path, made_by: str, read: Callable[..., T], *args: Any) -> T:
    """Return ``read(*args)``; ArtifactError naming ``path`` (a file or folder of the scenario)
    if what it reads is damaged (truncated XML, a net SUMO cannot load)."""
    try:
        return read(*args)
    except _SCENARIO_ERRORS as exc:
        raise damaged(path, exc, made_by) from None


def scfg_days(files: SumoRun) -> list[str]:
    """Return the days the scenario simulated (its truth/scenario.json)."""
    days = read_json(files.truth_summary, ("days",), made_by="cabbie simulate sumo")["days"]
    if not isinstance(days, list):
        raise damaged(files.truth_summary, TypeError("days is not a list"), "cabbie simulate sumo")
    return days


def _count(share: float, n: int) -> int:
    """Return how many of ``n`` candidates a share (%) chooses (at least one)."""
    return min(n, max(1, math.ceil(share / 100 * n)))


def _scenario(path: Path) -> tuple[SumoRun, SumoConfig]:
    """Return RUN's SUMO files and scenario settings; CabbieError if RUN has no scenario."""
    files = SumoRun(path)
    need = [files.net_dir / "net.net.xml", files.truth_summary, files.equilibrium_dir / "load.xml"]
    missing = [p for p in need if not p.exists()]
    if missing and files.truth_city.exists():  # a built-in city: never make SUMO's over it
        raise CabbieError(
            f"{path}: a built-in city (`cabbie simulate city`), not a SUMO scenario; make one "
            "with `cabbie simulate sumo --out NEW_RUN` in a new directory"
        )
    if missing:
        raise CabbieError(
            f"{path}: no SUMO scenario ({missing[0]} is missing): make one with "
            f"`cabbie simulate sumo --out {path}` first"
        )
    made_by = "cabbie simulate sumo"
    c = read_json(files.truth_summary, ("config",), made_by=made_by)["config"]
    try:
        c = {k: tuple(v) if isinstance(v, list) else v for k, v in dict(c).items()}
        _check_types(c)
        return files, SumoConfig(**c)
    except (TypeError, ValueError) as exc:  # an unknown key, a wrong type, a bad value
        why = ValueError(f"its config does not fit this cabbie's SumoConfig: {shorten(str(exc))}")
        raise damaged(files.truth_summary, why, made_by) from None


def _check_types(config: dict[str, Any]) -> None:
    """Raise TypeError naming the first setting whose value is not of its default's type (a
    dataclass takes any value; a wrong one would fail much later, as a traceback)."""
    defaults = asdict(SumoConfig())
    for key, value in config.items():
        want = defaults.get(key)
        if want is None:
            continue  # an unknown key: SumoConfig names it
        if isinstance(want, tuple):
            ok = isinstance(value, tuple) and len(value) == len(want)
            ok = ok and all(_same_kind(v, w) for v, w in zip(value, want, strict=True))
        else:
            ok = _same_kind(value, want)
        if not ok:
            raise TypeError(f"{key}: {shorten(repr(value))} is not like {want!r}")


def _same_kind(value: object, want: object) -> bool:
    if isinstance(want, bool) or isinstance(value, bool):
        return isinstance(value, bool) and isinstance(want, bool)
    if isinstance(want, int | float):
        return isinstance(value, float if type(want) is float else int) or (
            isinstance(want, float) and isinstance(value, int)
        )
    return isinstance(value, type(want))


def _window(scfg: SumoConfig, cfg: LoopConfig) -> Window:
    """Return the simulated window (see :class:`loop.Window`); CabbieError if it is not within
    the scenario's hours or does not start at a slot boundary."""
    h0, h1 = scfg.hours
    start, end = cfg.start_h * 3600, cfg.end_h * 3600
    if not (h0 <= cfg.start_h and cfg.end_h <= h1):
        raise CabbieError(f"--window {cfg.start_h:g}-{cfg.end_h:g}: need within {h0:g}-{h1:g}")
    if (start - h0 * 3600) % scfg.slot_s:
        raise CabbieError(f"--window start {cfg.start_h:g}: need a slot boundary")
    stop = min(end + cfg.drain_h * 3600, scfg.end_s)
    return Window(begin_s=max(scfg.begin_s, start - scfg.slot_s - 600), start_s=start,
                  end_s=end, stop_s=stop)  # fmt: skip


def load_equilibrium(cfg: SumoConfig, net: Network, folder: Path) -> Equilibrium:
    """Return the scenario's equilibrium from its files (marouter is not run again): the
    template trips redrawn with their seed (``demand.equilibrium``), marouter's routes and
    loads read back."""
    trips = od_trips(
        round(HEADROOM * cfg.background_per_day), cfg, net, np.random.default_rng([cfg.seed, 1])
    )
    routes, probs = read_routes(folder / "equilibrium.rou.xml", len(trips))
    return Equilibrium(trips, routes, probs, read_load(folder / "load.xml", net, cfg))


def loop_day(
    files: SumoRun,
    cfg: SumoConfig,
    net: Network,
    graph: RoadGraph,
    eq: Equilibrium,
    window: Window,
    d: int,
    seed: int,
    *,
    link: RoadLink | None = None,
) -> LoopDay:
    """Return day ``d`` under ``seed`` (route files written; see the module); with ``link``
    the roads loop's day (candidates on RUN/roads, re-planned every ``CURRENT_S``)."""
    folder = files.root / "loop" / "days" / f"{d:03d}" / f"s{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([cfg.seed, 2, d])  # the scenario's day: its factors first
    factors = day_factors(cfg, net, rng)
    if seed:
        rng = np.random.default_rng([cfg.seed, 7, d, seed])
    background, fare_file = folder / "background.rou.xml", folder / "fares.rou.xml"
    replay(eq, factors, cfg, rng, background)
    day_fares = fares(cfg, net, factors, rng)
    with fare_file.open("w") as f:
        f.write("<routes>\n")
        for i in np.flatnonzero((day_fares.depart >= window.begin_s)
                                & (day_fares.depart < window.stop_s)):  # fmt: skip
            path = fastest_route(graph, net.free_time, int(day_fares.origin[i]),
                                 int(day_fares.dest[i]))  # fmt: skip
            if path is None or len(path) < 2:
                continue
            edges = " ".join(net.edges[e] for e in path)
            f.write(f'  <vehicle id="f{i}" depart="{day_fares.depart[i]:.0f}" '
                    f'departLane="best"><route edges="{edges}"/></vehicle>\n')  # fmt: skip
        f.write("</routes>\n")
    ids, depart, origin, dest = _candidates(background, net, window)
    if link is not None:
        on = (link.road_of[origin] >= 0) & (link.road_of[dest] >= 0)
        ids = tuple(v for v, ok in zip(ids, on, strict=True) if ok)
        depart, origin, dest = depart[on], origin[on], dest[on]
    sumo_seed = int(np.random.default_rng([cfg.seed, 8, d, seed]).integers(2**31))
    return LoopDay(cfg, files.net_dir / "net.net.xml", net, graph, (background, fare_file),
                   factors, window, ids, depart, origin, dest, sumo_seed,
                   roads=link is not None, replan_s=CURRENT_S)  # fmt: skip


def _candidates(
    path: Path, net: Network, window: Window
) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
    """Return the background vehicles departing in [start, end) of the window with a route of
    at least two edges: ids, departures, first and last edge indices."""
    index = {e: i for i, e in enumerate(net.edges)}
    ids, dep, org, dst = [], [], [], []
    for _, el in ET.iterparse(path, events=("end",)):
        if el.tag != "vehicle":
            continue
        t = float(el.get("depart", "0"))
        route = el.find("route")
        edges = (route.get("edges", "") if route is not None else "").split()
        if window.start_s <= t < window.end_s and len(edges) >= 2:
            a, b = index.get(edges[0]), index.get(edges[-1])
            if a is not None and b is not None:
                ids.append(el.get("id", ""))
                dep.append(t)
                org.append(a)
                dst.append(b)
        el.clear()
    return (tuple(ids), np.array(dep), np.array(org, dtype=np.int64),
            np.array(dst, dtype=np.int64))  # fmt: skip


def _router_inputs(run: Run, name: str, roads: bool = False) -> list[Path]:
    """Return the files a cabbie strategy depends on: the run's maps and split, and its trained
    model's folder (weights, config, stage.json: the forecast it was trained on); on roads the
    edge maps, the road network and the models and forecasts under RUN/roads."""
    if roads:
        folders = [f / name for f in sorted(run.roads_dir.glob("*")) if (f / name).is_dir()]
        model = [p for f in folders for p in sorted(f.iterdir())
                 if p.suffix in (".pt", ".npz", ".json") and p.name != "metrics.json"]  # fmt: skip
        fc = sorted((run.roads_dir / "forecast").glob("*/forecast.npz"))
        turns = [run.road_turns] if run.road_turns.exists() else []
        return [run.etm, run.road_edges, *turns, run.split_path, *fc, *model]
    folders = [run.vin_root / name, maxent_root(run) / name]
    model = [p for f in folders if f.is_dir() for p in sorted(f.iterdir())
             if p.suffix in (".pt", ".npz", ".json") and p.name != "metrics.json"]  # fmt: skip
    return [run.ttm, run.split_path, run.truth_ttm, *model]


def _record(r: LoopResult, fp: str, candidates: int) -> dict[str, Any]:
    """Return a simulation's result file: its trips' times (NaN as null) and costs."""

    def nums(a: np.ndarray) -> list[float | None]:
        return [float(x) if np.isfinite(x) else None for x in a]

    return {
        "fingerprint": fp,
        "vehicles": r.vehicles,
        "depart": nums(r.depart),
        "arrive": nums(r.arrive),
        "candidates": candidates,
        "corridor": r.corridor,
        "fallback": r.fallback,
        "route_m": r.route_m,
        "inside_m": r.inside_m,
        "teleports": r.teleports,
        "vehicle_seconds": r.vehicle_seconds,
        "wall_s": r.wall_s,
        "plan_s": r.plan_s,
        "planned": r.planned,
        "repaired": r.repaired,
        "repairs": r.repairs,
        "unplanned": r.unplanned,
    }


def trip_times(sim: dict[str, Any], stop_s: float) -> dict[str, float]:
    """Return each chosen trip's travel time (s): arrival - departure; a trip still on the road
    at the stop counts until the stop (a lower bound); one that never departed is NaN."""
    dep = np.array([np.nan if x is None else x for x in sim["depart"]], dtype=np.float64)
    arr = np.array([np.nan if x is None else x for x in sim["arrive"]], dtype=np.float64)
    tt = np.where(np.isfinite(arr), arr, stop_s) - dep
    return dict(zip(sim["vehicles"], tt, strict=True))


def summarise(
    sims: dict[tuple[int, int, str, float], dict[str, Any]],
    cfg: LoopConfig,
    days: list[int],
    routers: list[str],
    window: Window,
) -> dict[str, Any]:
    """Return results.json: per strategy and share the trips (pooled over days and seeds),
    their mean travel time and the paired savings (baseline - strategy, s and %; positive:
    the strategy is faster) with 95% bootstrap intervals over trips."""
    table: list[dict[str, Any]] = []
    top = max(cfg.shares)  # the share the equilibrium was simulated with (it holds the others)
    long_s: dict[float, float | None] = {}
    for p in cfg.shares:
        times = {
            s: _pooled(sims, s, p, days, cfg.seeds, window, top) for s in (*BASELINES, *routers)
        }
        keys = sorted(times[SUMO])
        groups = _groups(sims, p, days, cfg.seeds, keys) if cfg.network == "roads" else {}
        long_s[p] = float(groups.pop("long_s")[0]) if groups else None
        for s in (*BASELINES, *routers):
            mine = np.array([times[s].get(x, np.nan) for x in keys])
            row: dict[str, Any] = {
                "strategy": s,
                "share": p,
                "trips": int(np.isfinite(mine).sum()),
                "mean_s": float(np.nanmean(mine)) if np.isfinite(mine).any() else None,
                "unfinished": _unfinished(sims, s, p, days, cfg.seeds, top),
                **(_as_planned(sims, s, p) if cfg.network == "roads" else _corridor(sims, s, p)),
            }
            for against in BASELINES:
                if against == s:
                    continue
                other = np.array([times[against].get(x, np.nan) for x in keys])
                row[f"saved_vs_{against}"] = _saved(other, mine)
            sumo = np.array([times[SUMO].get(x, np.nan) for x in keys])
            row["by"] = {
                g: {"trips": int(np.isfinite(mine[m]).sum()),
                    "mean_s": float(np.nanmean(mine[m])) if np.isfinite(mine[m]).any() else None,
                    "saved_vs_sumo": _saved(sumo[m], mine[m]) if s != SUMO else None}
                for g, m in groups.items()
            }  # fmt: skip
            table.append(row)
    return {
        "config": asdict(cfg),
        "days": days,
        "window": asdict(window),
        "strategies": [*BASELINES, *routers],
        "rows": table,
        "long_s": {f"{p:g}": v for p, v in long_s.items()},
    }


def _saved(base: np.ndarray, mine: np.ndarray) -> dict[str, float | None]:
    """Return the paired saving base - mine (s, %) with its 95% bootstrap interval."""
    b = paired_bootstrap(base, mine)
    ref = float(np.nanmean(base[np.isfinite(mine)])) if b["n"] else float("nan")
    return _nan_none({**b, "pct": 100 * b["diff"] / ref})


#: The groups results on roads are split into (``LONG_S``, ``maps.PEAK_HOURS``).
GROUPS = ("short", "long", "peak", "off-peak")


def _groups(
    sims: dict[tuple[int, int, str, float], dict[str, Any]],
    share: float,
    days: list[int],
    seeds: int,
    keys: list[str],
) -> dict[str, np.ndarray]:
    """Return per group of ``GROUPS`` the mask over ``keys`` (day/seed/vehicle) of its trips:
    by free-flow time (short < threshold <= long: ``LONG_S`` or the median trip's free-flow
    time where that is shorter; under "long_s", as a 1-element array) and by departure (under
    SUMO's routing) in or out of the peak hours."""
    free: dict[str, float] = {}
    depart: dict[str, float] = {}
    for d in days:
        for k in range(seeds):
            sim = sims[(d, k, SUMO, share)]
            ff = sim.get("free_s") or [None] * len(sim["vehicles"])
            for v, f, t in zip(sim["vehicles"], ff, sim["depart"], strict=True):
                free[f"{d}/{k}/{v}"] = np.nan if f is None else f
                depart[f"{d}/{k}/{v}"] = np.nan if t is None else t
    f = np.array([free.get(x, np.nan) for x in keys])
    h = np.array([depart.get(x, np.nan) for x in keys]) / 3600
    peak = np.any([(h >= a) & (h < b) for a, b in PEAK_HOURS], axis=0)
    cut = min(LONG_S, float(np.nanmedian(f))) if np.isfinite(f).any() else LONG_S
    return {"short": f < cut, "long": f >= cut, "peak": peak,
            "off-peak": np.isfinite(h) & ~peak, "long_s": np.array([cut])}  # fmt: skip


def _as_planned(
    sims: dict[tuple[int, int, str, float], dict[str, Any]], strategy: str, share: float
) -> dict[str, float | None]:
    """Return the share of a road router's routes set as planned (the others needed a turn
    repaired), the repairs per route and the share of its plans that found no route (None for
    the baselines)."""
    mine = [v for k, v in sims.items() if k[2] == strategy and k[3] == share]
    ok, fixed = (sum(int(v.get(x, 0)) for v in mine) for x in ("planned", "repaired"))
    none, repairs = (sum(int(v.get(x, 0)) for v in mine) for x in ("unplanned", "repairs"))
    plans = ok + fixed + none
    return {
        "as_planned": ok / (ok + fixed) if ok + fixed else None,
        "repairs_per_route": repairs / (ok + fixed) if ok + fixed else None,
        "no_route": none / plans if plans else None,
    }


def _pooled(
    sims: dict[tuple[int, int, str, float], dict[str, Any]],
    strategy: str,
    share: float,
    days: list[int],
    seeds: int,
    window: Window,
    top: float,
) -> dict[str, float]:
    """Return the travel times of ``share``'s trips under ``strategy``, keyed day/seed/vehicle."""
    out: dict[str, float] = {}
    for d in days:
        for k in range(seeds):
            mine = sims[(d, k, SUMO, share)]["vehicles"]
            key = (d, k, strategy, share if strategy != EQUILIBRIUM else top)
            tt = trip_times(sims[key], window.stop_s)
            out.update({f"{d}/{k}/{v}": tt[v] for v in mine})
    return out


def _unfinished(
    sims: dict[tuple[int, int, str, float], dict[str, Any]],
    strategy: str,
    share: float,
    days: list[int],
    seeds: int,
    top: float,
) -> int:
    """Return how many of the share's trips were still on the road at the stop."""
    n = 0
    for d in days:
        for k in range(seeds):
            mine = set(sims[(d, k, SUMO, share)]["vehicles"])
            key = (d, k, strategy, share if strategy != EQUILIBRIUM else top)
            s = sims[key]
            n += sum(
                v in mine and dep is not None and arr is None
                for v, dep, arr in zip(s["vehicles"], s["depart"], s["arrive"], strict=True)
            )
    return n


def _corridor(
    sims: dict[tuple[int, int, str, float], dict[str, Any]], strategy: str, share: float
) -> dict[str, float | None]:
    """Return the share of a cabbie strategy's road routes wholly in their grid route's corridor
    and the share of their length in it (None for the baselines)."""
    mine = [v for k, v in sims.items() if k[2] == strategy and k[3] == share]
    routes = sum(int(v.get("corridor", 0)) + int(v.get("fallback", 0)) for v in mine)
    metres = sum(float(v.get("route_m", 0.0)) for v in mine)
    return {
        "in_corridor": sum(int(v.get("corridor", 0)) for v in mine) / routes if routes else None,
        "corridor_length": sum(float(v.get("inside_m", 0.0)) for v in mine) / metres
        if metres
        else None,
    }


def _nan_none(d: dict[str, float]) -> dict[str, float | None]:
    """Return ``d`` with NaN values as None (JSON null)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
