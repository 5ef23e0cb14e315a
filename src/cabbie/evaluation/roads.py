"""``cabbie evaluate --network roads``: every router on the road graph, scored on the same test
trips; RUN/roads/report/.

Test cases: the matched trips (RUN/roads/traversals.parquet) of the test days with at least
two edges. A case starts at the end of its first edge (departure: the time it left it) and
ends on its last edge; the driver's route is the matched edge sequence (a gap in it, two
edges no junction joins, leaves the driver unscored on that case). Routers are those of
``routing.routers.ROUTERS`` handed the road ``Known`` (``known.build_known(..., network=
"roads")``); the oracle and the true-map Dijkstras plan on the maps the trip meets.

Per case: success (the route ends on the destination edge within ``CAP_FACTOR`` x the hop
diameter of the line graph; else it fails); the route timed edge by edge on the maps of the
slots it passes (``graph.time_routes``: the true edge maps RUN/truth/etm.npz where the run has
them, else the filled GPS edge maps, the only case where a router is scored on the maps it may
have planned on); regret against the time-dependent oracle; time saved against the driver's
matched route timed the same way; route match against the driver (PROCAB, Ziebart et al.
2008: the share of the driver's distance the route shares, ``match``, and whether it is at
least 90%, ``match90``; edge precision and recall by count). Per test decision: next-edge top-1
of every router that ranks. Paired bootstrap intervals of the reference (the first VIN that
ran, by ``REFERENCES``) against every other method on regret, and of every method against
Dijkstra on the current map.

``cases_from`` (``evaluate --network roads --test-input``): the test cases and decisions are
another run's trips (other vehicles' fixes ingested with RUN's settings and matched onto RUN's
network, ``evaluation.external``) on RUN's test days, read by the same code through
``CasesFrom``; routers, maps and models are RUN's; the report goes to EXT/roads/report/.
Without truth (real data) every route is timed on RUN's filled GPS edge maps: the mean time
RUN's own vehicles took on each edge in each slot (blanks: the slot's, then the edge's median,
then free flow) - the time a route takes on those maps, not what a cab would take on it.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cabbie.evaluation.agreement import driver_agreement, route_match
from cabbie.evaluation.external import external_days, match_summary
from cabbie.evaluation.scoring import mean_std, paired_bootstrap, regret_stats
from cabbie.graph import time_routes
from cabbie.known import Known, build_known, road_truth, run_roles
from cabbie.maps import TrafficMaps
from cabbie.progress import Progress
from cabbie.roads.edgemaps import EdgeMaps, day_slot
from cabbie.routing.labels import label
from cabbie.routing.routers import (
    ORACLE,
    Queries,
    Router,
    Setting,
    States,
    forecast_dijkstra_methods,
    make_routers,
)
from cabbie.run import Run, RunError, fingerprint, read_parquet, write_json, write_parquet
from cabbie.timezone import seconds_of_day
from cabbie.vin.edges import hop_diameter
from cabbie.vin.edgetrain import WEIGHTS, edge_demos

#: A route may take at most this many times the line graph's hop diameter turns.
CAP_FACTOR = 4
#: The method the others are compared with: the first of these that ran (else the first VIN).
REFERENCES = tuple(f"{f}vin{td}" for td in ("-td", "") for f in ("lstm-", "gp-", "ha-", ""))
BASELINE = "dijkstra"
PERIODS = ("all", "peak", "offpeak")
MATCH_SHARE = 0.9


class CasesFrom(Run):
    """RUN with another run's trips: RUN's maps, split, network, forecasts and models; the trips,
    matched routes and edge demonstrations of ``ext``, so that one loader reads both."""

    def __init__(self, run: Run, ext: Run) -> None:
        super().__init__(run.root)
        self.ext = ext

    @property
    def trips(self) -> Path:
        """Return the external run's trips.parquet."""
        return self.ext.trips

    @property
    def traversals(self) -> Path:
        """Return the external run's matched routes."""
        return self.ext.traversals

    @property
    def edge_demos(self) -> Path:
        """Return the external run's edge-level demonstrations."""
        return self.ext.edge_demos


@dataclass
class RoadCases:
    """One row per test trip on roads."""

    trip_id: np.ndarray
    day: np.ndarray
    slot: np.ndarray
    t0: np.ndarray  # departure, seconds after local midnight
    depart_ms: np.ndarray  # departure, ms since the epoch, UTC
    origin: np.ndarray  # first edge (a line-graph node)
    dest: np.ndarray  # last edge
    driver: list[np.ndarray]  # the matched edge sequence, origin .. dest
    driver_ok: np.ndarray  # consecutive edges are joined at a junction
    peak: np.ndarray

    def __len__(self) -> int:
        return len(self.origin)

    @property
    def queries(self) -> Queries:
        return Queries(self.origin, self.dest, self.day, self.slot, self.t0)


def load_road_cases(
    run: Run, known: Known, maps: TrafficMaps, max_cases: int | None, role: str = "test"
) -> RoadCases:
    """Return the test trips (those of ``role``) of RUN on its road network (the module's
    rule)."""
    net = known.roads
    assert net is not None
    cols = ["trip_id", "seq", "edge", "t_exit"]
    trav = read_parquet(run.traversals, cols, made_by="cabbie match").sort_by(
        [("trip_id", "ascending"), ("seq", "ascending")]
    )
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    roles = run_roles(run, maps, trips, known.split).trip
    test = trips["trip_id"].to_numpy()[roles == role]
    tid = trav["trip_id"].to_numpy()
    edge = trav["edge"].to_numpy().astype(np.int64)
    t_exit = trav["t_exit"].cast(pa.int64()).to_numpy()
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]]) if len(tid) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(tid)]
    keep = np.isin(tid[starts], test) & (ends - starts >= 2)
    starts, ends = starts[keep], ends[keep]
    if max_cases is not None and len(starts) > max_cases:
        pick = np.sort(np.random.default_rng(0).choice(len(starts), max_cases, replace=False))
        starts, ends = starts[pick], ends[pick]
    depart = t_exit[starts].astype(np.int64)
    day, slot, inside = day_slot(depart / 1000.0, maps)
    starts, ends, depart, day, slot = (a[inside] for a in (starts, ends, depart, day, slot))
    driver = [edge[a:b] for a, b in zip(starts, ends, strict=True)]
    ok = np.array([bool((net.v[p[:-1]] == net.u[p[1:]]).all()) for p in driver], dtype=bool)
    return RoadCases(
        trip_id=tid[starts],
        day=day,
        slot=slot,
        t0=seconds_of_day(depart / 1000.0, maps.tz),
        depart_ms=depart,
        origin=edge[starts],
        dest=edge[ends - 1],
        driver=driver,
        driver_ok=ok,
        peak=maps.peak_slots()[slot],
    )


@dataclass
class RoadScore:
    """One router's routes and per-case results."""

    method: str
    model: str
    uses_truth: bool
    routes: list[np.ndarray]
    success: np.ndarray
    seconds: np.ndarray  # time-dependent travel time (NaN: failed)
    match: np.ndarray  # share of the driver's distance shared (NaN: driver unscored)
    precision: np.ndarray
    recall: np.ndarray
    hit1: np.ndarray | None
    regret: np.ndarray | None = None
    saved: np.ndarray | None = None


def score_road_router(
    router: Router, c: RoadCases, known: Known, score: np.ndarray, cap: int, states: States,
    action: np.ndarray,
) -> RoadScore:  # fmt: skip
    """Plan every case with ``router``; time, match and rank."""
    net = known.roads
    assert net is not None
    paths = [np.asarray(p, dtype=np.int64) for p in router.plan(c.queries, known)]
    reach = np.array(
        [
            len(p) > 0 and p[-1] == d and len(p) - 1 <= cap
            for p, d in zip(paths, c.dest, strict=True)
        ]
    )
    t = time_routes(known.graph, score, paths, c.day, c.t0, slot_start=known.first_slot_s,
                    slot_s=known.slot_s, ok=reach)  # fmt: skip
    ok = reach & np.isfinite(t.eta)
    m = np.full((len(c), 3), np.nan)
    for i in np.flatnonzero(ok & c.driver_ok):
        m[i] = route_match(paths[i], c.driver[i], net.length)
    top = router.rank(states, known, 1)
    return RoadScore(
        method=router.method,
        model=router.name,
        uses_truth=router.uses_truth,
        routes=paths,
        success=ok,
        seconds=np.where(ok, t.eta, np.nan),
        match=m[:, 0],
        precision=m[:, 1],
        recall=m[:, 2],
        hit1=None if top is None else top[:, 0] == action,
    )


def road_inputs(run: Run) -> list[Any]:
    """Return the files a road evaluation reads."""
    paths = [run.ttm, run.trips, run.split_path, run.road_edges, run.road_nodes, run.road_turns]
    paths += [run.etm]
    paths += [run.traversals, run.edge_demos, run.truth_etm]
    paths += sorted(run.road_forecast_root.glob("*/forecast.npz"))
    paths += sorted(run.road_models_root.glob(f"*/{WEIGHTS}"))
    return [p for p in paths if p.exists()]


def evaluate_roads(
    run_dir: Any,
    *,
    max_cases: int | None = None,
    progress: Progress | None = None,
    cases_from: Run | None = None,
) -> dict[str, Any]:
    """Score every router of RUN on its road network; write RUN/roads/report/ (results.json,
    routes.parquet, report.md), or EXT/roads/report/ with ``cases_from``; return the results."""
    run = run_dir if isinstance(run_dir, Run) else Run(run_dir)
    maps = TrafficMaps.load(run.ttm)
    known = build_known(run, "days", maps=maps, network="roads")
    src = run if cases_from is None else CasesFrom(run, cases_from)
    ext_inputs = [] if cases_from is None else [src.trips, src.traversals, src.edge_demos]
    fp = fingerprint({"max_cases": max_cases, "network": "roads"}, *road_inputs(run), *ext_inputs)
    c = load_road_cases(src, known, maps, max_cases)
    if not len(c):
        where = (cases_from or run).root
        raise RunError(f"{where}: no matched trip of two edges or more on {run.root}'s test days")
    truth = road_truth(run, EdgeMaps.load(run.etm))
    score = truth if truth is not None and np.isfinite(truth).all() else None
    if score is None:  # GPS edge maps where the run has no (complete) truth
        gps = known.filled(EdgeMaps.load(run.etm).etm.astype(np.float64))
        score = gps if truth is None else np.where(np.isfinite(truth), truth, gps)
    setting = Setting(run=run, known=known, score=score, has_truth=truth is not None,
                      recorded=[p if ok else p[:1] for p, ok in zip(c.driver, c.driver_ok,
                                                                   strict=True)])  # fmt: skip
    routers = make_routers(setting)
    d = edge_demos(src, known)
    d = d.take(d.role == "test")
    states = States(d.day, d.slot, d.node * 0, d.node * 0, d.dest, node=d.node)
    cap = CAP_FACTOR * hop_diameter(known.graph)
    per: list[RoadScore] = []
    for i, r in enumerate(routers):
        if progress:
            progress("evaluate", i, len(routers))
        per.append(score_road_router(r, c, known, score, cap, states, d.action))
    if progress:
        progress("evaluate", len(routers), len(routers))
    oracle = next((p for p in per if p.method == ORACLE), None)
    driver = next((p for p in per if p.method == "driver"), None)
    if oracle is None or driver is None:
        raise ValueError("ROUTERS must keep the oracle and the driver (the others relate to them)")
    for p in per:
        with np.errstate(all="ignore"):
            p.regret = (p.seconds - oracle.seconds) / oracle.seconds
            p.saved = (driver.seconds - p.seconds) / driver.seconds
    results = road_results(run, c, per, truth is not None, cap, d.dropped)
    results["forecasts"] = sorted(known.forecasts)
    results["vs_forecast_dijkstra"] = forecast_pairs(c, per, forecast_dijkstra_methods(known))
    assert known.roads is not None
    results["driver_agreement"] = driver_agreement(  # among the drivers scored
        src, known.roads, maps, c.trip_id, {p.method: p.match for p in per}
    )
    if cases_from is not None:
        match = match_summary(cases_from)
        results["external"] = {"run": str(cases_from.root), **external_days(run, cases_from),
                               "trips_matched": match.get("trips_by_status", {}).get("matched"),
                               "matched_share": match.get("matched_share")}  # fmt: skip
    out = (cases_from or run).road_report_dir
    run.clear_done(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "results.json", results)
    write_parquet(routes_table(c, per, known), out / "routes.parquet")
    (out / "report.md").write_text(road_report_md(results))
    run.mark_done(out, fp, cases=len(c), routers=[p.model for p in per])
    return results


def _mean(x: np.ndarray | None, m: np.ndarray) -> float:
    if x is None:
        return float("nan")
    v = np.asarray(x, dtype=np.float64)[m]
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else float("nan")


def summarize_road(p: RoadScore, c: RoadCases, m: np.ndarray) -> dict[str, float]:
    """Return one router's metrics over the cases ``m``."""
    assert p.regret is not None
    ok = m & p.success
    match = p.match[m]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return {
            "cases": int(m.sum()),
            "success": float(p.success[m].mean()) if m.any() else float("nan"),
            **regret_stats(p.regret[ok]),
            "td_saved": _mean(p.saved, ok),
            "seconds": _mean(p.seconds, ok),
            "match": _mean(p.match, m),
            "match90": float(np.nanmean(match >= MATCH_SHARE))
            if np.isfinite(match).any()
            else float("nan"),
            "edge_precision": _mean(p.precision, m),
            "edge_recall": _mean(p.recall, m),
        }


def _by_method(per: list[RoadScore]) -> dict[str, list[RoadScore]]:
    out: dict[str, list[RoadScore]] = {}
    for p in per:
        out.setdefault(p.method, []).append(p)
    return out


def _seed_mean(runs: list[RoadScore], key: str) -> np.ndarray:
    stack = [np.asarray(getattr(r, key), dtype=np.float64) for r in runs]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.asarray(np.nanmean(np.stack(stack), axis=0))


def road_results(
    run: Run, c: RoadCases, per: list[RoadScore], has_truth: bool, cap: int, dropped: int
) -> dict[str, Any]:
    """Return results.json: per method (mean and std over seeds) and period, and the paired
    intervals of regret: the reference against every other method and every method against
    Dijkstra on the current map."""
    periods = {"all": np.ones(len(c), bool), "peak": c.peak, "offpeak": ~c.peak}
    methods: dict[str, Any] = {}
    by = _by_method(per)
    for method, runs in by.items():
        seeds = [{k: summarize_road(r, c, m) for k, m in periods.items()} for r in runs]
        hits = [r.hit1 for r in runs if r.hit1 is not None]
        methods[method] = {
            "label": label(method),
            "hindsight": any(r.uses_truth for r in runs),
            "models": [r.model for r in runs],
            "seeds": len(runs),
            "top1": mean_std([float(h.mean()) for h in hits if len(h)]) if hits else None,
            **{k: {s: mean_std([x[k][s] for x in seeds]) for s in seeds[0][k]} for k in periods},
        }
    vins = [m for m in by if m.endswith(("-vin-td", "-vin")) or m in ("vin", "vin-td")]
    ref = next((m for m in REFERENCES if m in by), vins[0] if vins else None)

    def boot(a: str, b: str, key: str = "regret") -> dict[str, Any]:
        ra, rb = _seed_mean(by[a], key), _seed_mean(by[b], key)
        return {k: paired_bootstrap(ra[m], rb[m]) for k, m in periods.items()}

    return {
        "run": str(run.root),
        "network": "roads",
        "truth": has_truth,
        "scored_on": "true edge maps" if has_truth else "GPS edge maps (filled)",
        "cases": len(c),
        "peak_cases": int(c.peak.sum()),
        "driver_unscored": int((~c.driver_ok).sum()),
        "test_decisions_dropped": dropped,
        "step_cap": cap,
        "reference": ref,
        "methods": methods,
        "bootstrap": {} if ref is None else {o: boot(ref, o) for o in by if o != ref},
        "vs_dijkstra": {} if BASELINE not in by else {
            o: boot(o, BASELINE) for o in by if o != BASELINE
        },
        # Route match (PROCAB's share of the driver's distance) against Dijkstra's, paired: the
        # measure that needs no truth, so the one to compare on real data.
        "match_vs_dijkstra": {} if BASELINE not in by else {
            o: boot(o, BASELINE, "match") for o in by if o != BASELINE
        },
    }  # fmt: skip


def forecast_pairs(
    c: RoadCases, per: list[RoadScore], dijkstra_of: dict[str, str]
) -> dict[str, Any]:
    """Return, per learned planner given a forecast (``<forecast>-vin[-td]``), its paired
    regret minus that of Dijkstra on the same forecast (``dijkstra_of``: forecast -> method):
    what the planner adds to "plan on the forecast"."""
    periods = {"all": np.ones(len(c), bool), "peak": c.peak, "offpeak": ~c.peak}
    by = _by_method(per)
    out: dict[str, Any] = {}
    for m in by:
        fc, vin, _ = m.partition("-vin")
        if not vin or dijkstra_of.get(fc) not in by:
            continue
        ra, rb = _seed_mean(by[m], "regret"), _seed_mean(by[dijkstra_of[fc]], "regret")
        out[m] = {"dijkstra": dijkstra_of[fc],
                  **{k: paired_bootstrap(ra[s], rb[s]) for k, s in periods.items()}}  # fmt: skip
    return out


def routes_table(c: RoadCases, per: list[RoadScore], known: Known) -> pa.Table:
    """Return every router's route of every case, with its edges (the network's own ids)."""
    net = known.roads
    assert net is not None
    ids = net.edge_id.astype(str)
    n = len(c)
    cols: dict[str, list[Any]] = {k: [] for k in (
        "method", "model", "trip_id", "day", "depart_utc", "edges", "success", "td_seconds",
        "regret", "match")}  # fmt: skip
    for p in per:
        assert p.regret is not None
        cols["method"] += [p.method] * n
        cols["model"] += [p.model] * n
        cols["trip_id"] += c.trip_id.tolist()
        cols["day"] += c.day.tolist()
        cols["depart_utc"] += c.depart_ms.tolist()
        cols["edges"] += [ids[r].tolist() for r in p.routes]
        cols["success"] += p.success.tolist()
        cols["td_seconds"] += p.seconds.tolist()
        cols["regret"] += p.regret.tolist()
        cols["match"] += p.match.tolist()
    return pa.table(
        {
            "method": pa.array(cols["method"], pa.string()),
            "model": pa.array(cols["model"], pa.string()),
            "trip_id": pa.array(cols["trip_id"], pa.int64()),
            "day": pa.array(cols["day"], pa.int32()),
            "depart_utc": pa.array(cols["depart_utc"], pa.int64()).cast(pa.timestamp("ms", "UTC")),
            "edges": pa.array(cols["edges"], pa.list_(pa.string())),
            "success": pa.array(cols["success"], pa.bool_()),
            "td_seconds": pa.array(cols["td_seconds"], pa.float64()),
            "regret": pa.array(cols["regret"], pa.float64()),
            "match": pa.array(cols["match"], pa.float64()),
        }
    )


def _pct(x: dict[str, float] | None) -> str:
    if not x or x.get("n", 0) == 0 or not math.isfinite(x["mean"]):
        return "-"
    return f"{100 * x['mean']:.1f}" + (f" ± {100 * x['std']:.1f}" if x["std"] else "")


def _interval(b: dict[str, float] | None) -> str:
    if not b or not math.isfinite(b.get("diff", math.nan)):
        return "-"
    return f"{100 * b['diff']:+.1f} [{100 * b['lo']:+.1f}, {100 * b['hi']:+.1f}]"


def _external_md(r: dict[str, Any]) -> list[str]:
    """Return the report's paragraphs on held-out trips and on timing without truth."""
    out = []
    if "external" in r:
        e = r["external"]
        share = e.get("matched_share")
        out += [f"Trips of other vehicles ({e['run']}, ingested with the run's settings, matched "
                f"onto its network with its matching settings): {e['trips']} trips, "
                f"{e.get('trips_matched')} matched "
                f"({'-' if share is None else f'{100 * share:.1f}%'}); {e['on_test_days']} on "
                f"the run's test days, {e['on_other_days_of_the_run']} on its other days (not "
                f"scored), {e['on_days_without_maps']} on days it has no maps for (left out). "
                f"Routers, maps and models are the run's.", ""]  # fmt: skip
    if not r["truth"]:
        out += ["No truth: each route is timed on the run's GPS edge maps (the mean time the "
                "run's own vehicles took on each edge in each slot it passes; blanks filled by "
                "the slot's, then the edge's median, then free flow). That is the time a route "
                "takes on those maps, not the time a cab would take on it (no stops, signals "
                "or pick-ups beyond what the edge means hold), and the oracle is the fastest "
                "route on them.", ""]  # fmt: skip
    return out


def road_report_md(r: dict[str, Any]) -> str:
    """Return report.md: the table of every method (all departures) and the intervals."""
    lines = [
        f"# Routes on roads: {r['run']}",
        "",
        f"{r['cases']} test trips ({r['peak_cases']} departing in a peak slot), timed on the "
        f"{r['scored_on']}; success: reaching the last edge within {r['step_cap']} turns. "
        f"Regret against the time-dependent oracle; match: PROCAB's share of the driver's "
        f"distance shared (match90: share of routes >= 90% matched); edge precision / recall "
        f"against the driver's matched route; top-1: the next edge at test decisions. "
        f"Hindsight methods (they read the truth or the trip scored) are marked *. Edge "
        f"forecasts: {', '.join(r.get('forecasts', [])) or 'none'} (Dijkstra plans on each: "
        f"dijkstra-<forecast>, the LSTM's dijkstra-predicted).",
        "",
        *_external_md(r),
        "| method | success % | TD regret % | regret p90 % | match % | match90 % | edge P % "
        "| edge R % | top-1 % | regret vs Dijkstra (95% CI) | match vs Dijkstra (95% CI) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m, row in r["methods"].items():
        a = row["all"]
        name = row["label"] + (" *" if row["hindsight"] else "")
        vs = r["vs_dijkstra"].get(m, {}).get("all")
        mvs = r.get("match_vs_dijkstra", {}).get(m, {}).get("all")
        lines.append(
            f"| {name} | {_pct(a['success'])} | {_pct(a['regret'])} | {_pct(a['regret_p90'])} "
            f"| {_pct(a['match'])} | {_pct(a['match90'])} | {_pct(a['edge_precision'])} "
            f"| {_pct(a['edge_recall'])} | {_pct(row['top1'])} | {_interval(vs)} "
            f"| {_interval(mvs)} |"
        )
    if r["reference"]:
        lines += ["", f"Paired regret difference, {r['reference']} minus each (95% CI, points):",
                  "", "| method | all | peak | off-peak |", "|---|---|---|---|"]  # fmt: skip
        for m, b in r["bootstrap"].items():
            lines.append(
                f"| {m} | {_interval(b['all'])} | {_interval(b['peak'])} "
                f"| {_interval(b['offpeak'])} |"
            )
    if r.get("vs_forecast_dijkstra"):
        lines += ["", "Paired regret difference, each learned planner minus Dijkstra on the same "
                  "forecast (95% CI, points):", "", "| method | Dijkstra | all | peak | off-peak |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for m, b in r["vs_forecast_dijkstra"].items():
            lines.append(f"| {m} | {b['dijkstra']} | {_interval(b['all'])} "
                         f"| {_interval(b['peak'])} | {_interval(b['offpeak'])} |")  # fmt: skip
    for kind in ("same_day", "any_day"):
        a = r.get("driver_agreement", {}).get(kind)
        if not a or not a["pairs"]:
            continue
        routers = ", ".join(f"{k} {100 * v:.1f}%" for k, v in a["routers"].items())
        lines += ["", f"Drivers' agreement ({kind.replace('_', ' ')}, same origin and "
                  f"destination edges, departures within {r['driver_agreement']['window_s']:.0f}"
                  f" s, every day's trips): {a['pairs']} ordered pairs of {a['trips']} trips; "
                  f"match {100 * a['match']:.1f}%, >= 90% matched {100 * a['match90']:.1f}%; "
                  f"the routers' match on the {a['cases']} test trips among them: "
                  f"{routers}."]  # fmt: skip
    return "\n".join(lines) + "\n"
