"""``cabbie evaluate``: score every router on the same test cases; write RUN/report/.

Per router and seed, per test case: success (the route ends at the destination within the step
cap of 4 x the grid's diameter, the VIN planner's own cap, applied to every router, and takes
no blocked move: ``reached`` without the second condition, ``blocked`` the share that reached
through a blocked move, see ``evaluation.scoring``); the paper's
saved time rate, eq. (14), ``(T_real - T_route) / T_real`` with ``T_route`` estimated on the
departure slot's own map for every move (the "TTM invariant assumption") and ``T_real`` the
recorded duration; and, beyond the paper, every route (the driver's included) timed on the maps
of the slots it passes through, the true maps where the run has them (RUN/truth), the GPS-built
maps otherwise: time-dependent saved time rate against the driver's route timed the same way,
and regret against the time-dependent oracle. Per test demonstration: top-1 / top-2 action
accuracy of every router that ranks actions (``Router.rank``: VINs by Q, Dijkstra by time to
go). The distribution of regret (mean, median, p90, p99, share above 25%) and the shares of
routes that revisit a cell or take a blocked move, per period. Means and standard deviations
over seeds (each statistic computed per seed); paired bootstrap intervals of the reference
model (LSTM-VIN) against every other method. The routers are those of
``routing.routers.ROUTERS``, plus the drivers' true paths (``driver-true``) on the built-in
city. Every router instance's route of every case goes to RUN/report/routes.parquet.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from cabbie.evaluation.external import external_days
from cabbie.evaluation.harness import Harness, PerCase, build_harness
from cabbie.evaluation.report import write_report
from cabbie.evaluation.scoring import (
    CAUSES,
    mean_std,
    paired_bootstrap,
    reaches,
    regret_causes,
    regret_stats,
    revisits,
    route_causes,
)
from cabbie.maxent.train import model_files
from cabbie.progress import Progress
from cabbie.routing.labels import label
from cabbie.routing.routers import DRIVER, ORACLE, ROUTERS, Router, States, make_routers
from cabbie.run import Run, fingerprint
from cabbie.vin.train import CONFIG, INPUTS, MODEL, discover_vins

# Table IV of the paper: top-1, top-2, success rate, saved time rate (%).
PAPER: dict[str, tuple[float | None, float | None, float, float]] = {
    "lstm-vin": (50.9, 73.0, 99.6, 62.2),
    "simple-vin": (49.5, 72.1, 98.4, 60.8),
    "dijkstra": (None, None, 100.0, 46.0),
    "gp-vin": (50.3, 72.8, 99.7, 61.6),
}
#: The method every other is compared with (paired bootstrap): the first of these that ran.
REFERENCES = ("lstm-vin-soft", "lstm-vin-cost", "lstm-vin")
PERIODS = ("all", "peak", "offpeak")
METRICS = ("top1", "top2", "success", "saved", "td_saved", "regret")
#: The distribution of each router's routes, per period (``summarize``).
DISTRIBUTION = (
    "reached",
    "blocked",
    "revisit",
    "regret_median",
    "regret_p90",
    "regret_p99",
    "regret_over_25",
    *CAUSES,
    *(f"regret_{c}" for c in CAUSES),
)

__all__ = ["evaluate", "evaluate_done", "label"]  # label: the CLI's table uses it


def score_router(h: Harness, router: Router, states: States) -> PerCase:
    """Plan the cases with ``router`` and rank the test states; return its timed routes (ratios
    to the oracle and driver: see ``relate``)."""
    c = h.cases
    paths = router.plan(c.queries, h.known)
    ok = reaches(paths, c.dest, h.cap)
    t14 = h.times(paths, ok, departure_map=True).seconds
    td = h.times(paths, ok, departure_map=False)
    with np.errstate(all="ignore"):
        saved = (c.real_s - t14) / c.real_s
    nan = np.full(len(c), np.nan)
    r = PerCase(
        model=router.name,
        routes=paths,
        ok=ok,
        blocked=td.blocked,
        revisit=revisits(paths),
        saved=saved,
        td_saved=nan,
        regret=nan,
        td_seconds=td.seconds,
        fallback_moves=td.fallback_moves,
        moves=td.moves,
        uses_truth=router.uses_truth,
    )
    top = router.rank(states, h.known, 2)
    if top is not None:
        action = h.demos.action[h.test_demos]
        r.hit1 = top[:, 0] == action
        r.hit2 = r.hit1 | (top[:, 1] == action)
    return r


def relate(r: PerCase, oracle: PerCase, driver: PerCase, cols: int) -> None:
    """Fill in time-dependent saved time against the driver, regret against the oracle and
    the cause of that regret (``scoring.route_causes`` on a grid of ``cols`` columns)."""
    with np.errstate(all="ignore"):
        r.td_saved = (driver.td_seconds - r.td_seconds) / driver.td_seconds
        r.regret = (r.td_seconds - oracle.td_seconds) / oracle.td_seconds
    r.cause = route_causes(r.routes, oracle.routes, cols)


def period_masks(h: Harness) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Return (test-case mask, test-demonstration mask) for all, peak and off-peak."""
    cp = h.cases.peak
    dp = h.maps.peak_slots()[h.demos.slot[h.test_demos]]
    return {
        "all": (np.ones(len(cp), dtype=bool), np.ones(len(dp), dtype=bool)),
        "peak": (cp, dp),
        "offpeak": (~cp, ~dp),
    }


def summarize(h: Harness, r: PerCase) -> dict[str, dict[str, float]]:
    """Return the router's metrics over all cases, peak and off-peak departures: ``METRICS``,
    ``DISTRIBUTION`` and the number of cases."""
    out = {}
    cause = r.cause if r.cause is not None else np.full(len(r.ok), "")
    for period, (m, dm) in period_masks(h).items():
        ok = r.ok & m

        def mean(x: np.ndarray, ok: np.ndarray = ok) -> float:
            v = x[ok & np.isfinite(x)]
            return float(v.mean()) if len(v) else float("nan")

        def share(x: np.ndarray | None, sel: np.ndarray = m) -> float:
            return float(x[sel].mean()) if x is not None and sel.any() else float("nan")

        out[period] = {
            "cases": int(m.sum()),
            "success": share(r.success),
            "reached": share(r.ok),
            "blocked": share(r.blocked),
            "revisit": share(r.revisit),
            "saved": mean(r.saved),
            "td_saved": mean(r.td_saved),
            **regret_stats(r.regret[ok]),
            **regret_causes(r.regret[ok], cause[ok]),
            "top1": share(r.hit1, dm),
            "top2": share(r.hit2, dm),
        }
    return out


def with_harness_routers(routers: list[Router], h: Harness) -> list[Router]:
    """Return ``routers`` with the harness's own (the drivers' true paths) after the driver."""
    extra = h.extra_routers()
    at = max((i + 1 for i, x in enumerate(routers) if x.method == DRIVER), default=len(routers))
    return [*routers[:at], *extra, *routers[at:]]


def score_all(
    h: Harness, routers: list[Router], progress: Progress | None = None
) -> dict[str, list[PerCase]]:
    """Score every router; return per method its seeds' results (routes included)."""
    states = h.states()
    per: dict[str, list[PerCase]] = {}
    for i, router in enumerate(routers):
        if progress:
            progress("evaluate", i, len(routers))
        per.setdefault(router.method, []).append(score_router(h, router, states))
    if progress:
        progress("evaluate", len(routers), len(routers))
    for ref in (ORACLE, DRIVER):
        if ref not in per:
            raise ValueError(f"no {ref!r} router: ROUTERS must keep it (the others relate to it)")
    oracle, driver = per[ORACLE][0], per[DRIVER][0]
    for runs in per.values():
        for r in runs:
            relate(r, oracle, driver, h.maps.grid.cols)
    return per


def evaluate_inputs(run: Run) -> list[Path]:
    """Return the files of RUN an evaluation reads (ingest, split, truth, forecasts, models)."""
    paths = [run.ttm, run.trips, run.moves, run.demos, run.split_path, run.truth_ttm]
    paths += [run.truth_trips, run.truth_paths]  # the drivers' true paths
    paths += sorted(run.forecast_root.glob("*/forecast.npz"))
    for name in (MODEL, CONFIG, INPUTS):  # every trained VIN
        paths += sorted(run.vin_root.glob(f"*/{name}"))
    paths += model_files(run)  # every trained MaxEnt IRL baseline
    return [p for p in paths if p.exists()]


def evaluate_fingerprint(run: Run, max_cases: int | None) -> str:
    """Return the fingerprint of an evaluation's settings (and router registry) and inputs."""
    return fingerprint({"max_cases": max_cases, "routers": list(ROUTERS)}, *evaluate_inputs(run))


def evaluate_done(run: Path | Run, *, max_cases: int | None = None) -> bool:
    """Return whether RUN/report holds an evaluation of exactly these settings and inputs."""
    r = run if isinstance(run, Run) else Run(run)
    if not r.results.exists():
        return False
    return r.stage_done(r.report_dir, evaluate_fingerprint(r, max_cases))


def evaluate(
    run: Path | Run,
    *,
    max_cases: int | None = None,
    progress: Progress | None = None,
    cases_from: Run | None = None,
) -> dict[str, Any]:
    """Score every router of RUN; write RUN/report/ (results.json, report.md/html, figures).

    ``cases_from``: score on the trips of this external run instead (``evaluation.external``);
    the report then goes to its report/ folder and RUN's is left alone.
    """
    r = run if isinstance(run, Run) else Run(run)
    h = build_harness(r, max_cases, cases_from=cases_from)
    fp = evaluate_fingerprint(r, max_cases)  # after the harness: it may write split.json
    out = cases_from or r
    out.clear_done(out.report_dir)
    routers = with_harness_routers(make_routers(h.setting(r)), h)
    per = score_all(h, routers, progress)
    results = _results(r, h, per)
    if cases_from is not None:
        results["external"] = {"run": str(cases_from.root), **external_days(r, cases_from)}
    write_report(r, h, results, per, out=out.report_dir)
    out.mark_done(out.report_dir, fp, cases=len(h.cases), routers=[x.name for x in routers])
    return results


def _results(run: Run, h: Harness, per: dict[str, list[PerCase]]) -> dict[str, Any]:
    methods: dict[str, Any] = {}
    trained = discover_vins(run)
    for method, runs in per.items():
        seeds = [summarize(h, r) for r in runs]
        methods[method] = {
            "label": label(method),
            # Reads the truth or the trips it is scored on (``Router.uses_truth``): not deployable.
            "hindsight": any(r.uses_truth for r in runs),
            "models": [d.name for d in trained.get(method, [])],  # RUN/vin/<name> folders
            "seeds": len(runs),
            "per_seed": seeds,
            **{
                period: {
                    k: mean_std([s[period][k] for s in seeds])
                    for k in (*METRICS, *DISTRIBUTION, "cases")
                }
                for period in PERIODS
            },
            "fallback_share": float(
                sum(r.fallback_moves for r in runs) / max(sum(r.moves for r in runs), 1)
            ),
        }
    others = (m for m in per if m.endswith("-vin") and m != "simple-vin")
    ref = next((m for m in REFERENCES if m in per), next(others, None))
    boot: dict[str, Any] = {}
    if ref is not None:
        boot = {other: _bootstrap(h, per[ref], per[other]) for other in per if other != ref}
    return {
        "run": str(run.root),
        "split": h.split,
        "truth": h.has_truth,
        "cases": len(h.cases),
        "peak_cases": int(h.cases.peak.sum()),
        "test_demos": len(h.test_demos),
        "step_cap": h.cap,
        "blocked_rule": h.blocked_rule,
        "true_paths": _true_paths(h),
        "reference": ref,
        "methods": methods,
        "bootstrap": boot,
        "paper": {
            k: dict(zip(("top1", "top2", "success", "saved"), v, strict=True))
            for k, v in PAPER.items()
        },
    }


def _true_paths(h: Harness) -> dict[str, int] | None:
    """Return how many test cases have (and lack) a true driven path; None without truth."""
    unmapped = h.true_unmapped
    if unmapped is None:
        return None
    return {"mapped": len(h.cases) - unmapped, "unmapped": unmapped}


def _seed_mean(runs: list[PerCase], key: str) -> np.ndarray:
    """Return the per-case (or per-demo) mean over seeds of ``key`` (NaN where never scored)."""
    stack = [
        np.asarray(getattr(r, key), dtype=np.float64) for r in runs if getattr(r, key) is not None
    ]
    if not stack:
        return np.array([])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # cases no seed scored stay NaN
        return np.asarray(np.nanmean(np.stack(stack), axis=0))


def _bootstrap(h: Harness, ref: list[PerCase], other: list[PerCase]) -> dict[str, Any]:
    """Paired bootstrap of reference minus other, per metric and period."""
    out: dict[str, Any] = {}
    for period, (cm, dm) in period_masks(h).items():
        row = {}
        for key in ("saved", "td_saved", "regret"):
            row[key] = paired_bootstrap(_seed_mean(ref, key)[cm], _seed_mean(other, key)[cm])
        a, b = _seed_mean(ref, "hit1"), _seed_mean(other, "hit1")
        if len(a) and len(b):
            row["top1"] = paired_bootstrap(a[dm], b[dm])
        out[period] = row
    return out
