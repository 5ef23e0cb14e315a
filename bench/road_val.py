"""Choose road planners' settings on validation days: every router of ``cabbie evaluate
--network roads`` scored the same way (time-dependent regret against the oracle on the true
edge maps, else the filled GPS ones) on the trips of the validation days, never the test days.

Prints each router's mean regret (all / peak / off-peak) and, per learned planner, the paired
regret difference (95% bootstrap interval, points) against Dijkstra on the current edge map
and against Dijkstra on the forecast it was given; and each one's learned weights of its two
reward maps (the current and the predicted edge map).

``--fade 1,2,inf,fitted`` also scores ``dijkstra-fade`` with each of those fades (half-lives in
slots of today's deviation from the HA forecast, ``routing.routers.FADE_HALF_LIFE``), each
against Dijkstra on the current edge map, and prints the fitted fade.

Usage: python bench/road_val.py RUN [--max-cases N] [--against MODEL] [--fade LIST]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from cabbie.evaluation.roads import CAP_FACTOR, load_road_cases, score_road_router
from cabbie.evaluation.scoring import paired_bootstrap
from cabbie.known import build_known, road_truth
from cabbie.maps import TrafficMaps
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.routing.routers import (
    ORACLE,
    EdgePlannerRouter,
    FadingDijkstra,
    Router,
    Setting,
    States,
    fit_fade,
    forecast_dijkstra_methods,
    make_routers,
)
from cabbie.run import Run
from cabbie.vin.edges import hop_diameter


def fmt(b: dict[str, float]) -> str:
    return f"{100 * b['diff']:+.2f} [{100 * b['lo']:+.2f}, {100 * b['hi']:+.2f}]"


def fades(text: str | None) -> list[Router]:
    """Return a FadingDijkstra per fade of ``--fade`` (half-lives in slots, inf, fitted)."""
    out: list[Router] = []
    for x in (text or "").split(","):
        if x:
            life = None if x == "fitted" else float(x)
            out.append(FadingDijkstra(half_life=life, method=f"dijkstra-fade-{x}"))
    return out


def main(run_dir: str, max_cases: int | None, against: str | None, fade: str | None) -> None:
    t0 = time.perf_counter()
    run = Run(run_dir)
    maps = TrafficMaps.load(run.ttm)
    known = build_known(run, "days", maps=maps, network="roads")
    c = load_road_cases(run, known, maps, max_cases, role="val")
    truth = road_truth(run, EdgeMaps.load(run.etm))
    gps = known.filled(EdgeMaps.load(run.etm).etm.astype(np.float64))
    score = gps if truth is None else np.where(np.isfinite(truth), truth, gps)
    setting = Setting(run=run, known=known, score=score, has_truth=truth is not None,
                      recorded=[p if ok else p[:1] for p, ok in zip(c.driver, c.driver_ok,
                                                                   strict=True)])  # fmt: skip
    empty = np.zeros(0, dtype=np.int64)
    states = States(empty, empty, empty, empty, empty, node=empty)
    cap = CAP_FACTOR * hop_diameter(known.graph)
    per = {r.name: score_road_router(r, c, known, score, cap, states, empty)
           for r in [*make_routers(setting), *fades(fade)]}  # fmt: skip
    oracle = next(p for p in per.values() if p.method == ORACLE)
    with np.errstate(all="ignore"):  # a trip the oracle times at 0 s has no regret
        regret = {k: (p.seconds - oracle.seconds) / oracle.seconds for k, p in per.items()}
    regret = {k: np.where(np.isfinite(r), r, np.nan) for k, r in regret.items()}
    periods = {"all": np.ones(len(c), bool), "peak": c.peak, "offpeak": ~c.peak}
    print(f"{run.root}: {len(c)} validation trips ({int(c.peak.sum())} peak), "
          f"scored on {'true' if truth is not None else 'GPS'} edge maps")  # fmt: skip
    print(f"{'router':28s} {'success':>8s} " + " ".join(f"{k:>8s}" for k in periods))
    for k, r in regret.items():
        means = [100 * float(np.nanmean(r[m])) for m in periods.values()]
        print(f"{k:28s} {100 * per[k].success.mean():7.1f}% "
              + " ".join(f"{v:7.2f}%" for v in means))  # fmt: skip
    fc_dijkstra = {m: f for f, m in forecast_dijkstra_methods(known).items()}
    by_method = {p.method: k for k, p in per.items()}
    for k, p in per.items():
        fc, vin, _ = p.method.partition("-vin")
        if not vin and not p.method.startswith(("maxent", "vin", "dijkstra-fade")):
            continue
        rows = [("dijkstra", "dijkstra")]
        if against is not None and against in per and against != k:
            rows.append((against, against))
        own = next((m for m, f in fc_dijkstra.items() if f == fc), None)
        if own is not None and own in by_method:
            rows.append((own, by_method[own]))
        for label, other in rows:
            b = {s: paired_bootstrap(regret[k][m], regret[other][m]) for s, m in periods.items()}
            print(f"{k} minus {label}: " + "  ".join(f"{s} {fmt(v)}" for s, v in b.items()))
    for r in make_routers(setting):
        if isinstance(r, EdgePlannerRouter):  # the two reward maps' learned weights
            w = torch.exp(r.model.mix.detach()) / 2
            print(f"{r.name}: weight of the current map {w[0]:.3f}, of the predicted {w[1]:.3f}")
    if fade and "ha" in known.forecasts:
        print("fitted fade beta[k]: " + " ".join(f"{b:.3f}" for b in fit_fade(known)))
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--max-cases", type=int, default=None)
    ap.add_argument("--against", help="also compare every learned planner with this one")
    ap.add_argument("--fade", help="fades of dijkstra-fade to score: half-lives, inf, fitted")
    a = ap.parse_args()
    main(a.run, a.max_cases, a.against, a.fade)
