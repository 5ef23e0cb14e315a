"""``cabbie evaluate``: score every router on the same test cases; write RUN/report/.

Per router and seed, per test case: success (the route ends at the destination within the step
cap of 4 x the grid's diameter, the VIN planner's own cap, applied to every router); the paper's
saved time rate, eq. (14), ``(T_real - T_route) / T_real`` with ``T_route`` estimated on the
departure slot's own map for every move (the "TTM invariant assumption") and ``T_real`` the
recorded duration; and, beyond the paper, every route (the driver's included) timed on the maps
of the slots it passes through, the true maps where the run has them (RUN/truth), the GPS-built
maps otherwise: time-dependent saved time rate against the driver's route timed the same way,
and regret against the time-dependent oracle. Per test demonstration: top-1 / top-2 action
accuracy (VINs, and Dijkstra read as a policy). Means and standard deviations over seeds;
paired bootstrap intervals of the reference model (LSTM-VIN) against every other method.
"""

from __future__ import annotations

import json
import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cabbie.evaluation.cases import Cases, load_cases
from cabbie.evaluation.scoring import (
    dijkstra_policy_hits,
    fill_blanks,
    mean_std,
    paired_bootstrap,
    route_times,
)
from cabbie.maps import TrafficMaps, direction_medians, peak_mask
from cabbie.routing.routers import (
    RecordedDriver,
    Router,
    StaticDijkstra,
    TimeDependentOracle,
    VINRouter,
    load_vin,
)
from cabbie.run import RunError
from cabbie.vin.train import Triads, load_triads, topk_hits

Progress = Callable[[str, int, int], None]

# Table IV of the paper: top-1, top-2, success rate, saved time rate (%).
PAPER: dict[str, tuple[float | None, float | None, float, float]] = {
    "lstm-vin": (50.9, 73.0, 99.6, 62.2),
    "simple-vin": (49.5, 72.1, 98.4, 60.8),
    "dijkstra": (None, None, 100.0, 46.0),
    "gp-vin": (50.3, 72.8, 99.7, 61.6),
}
LABELS = {
    "lstm-vin": "LSTM-VIN",
    "simple-vin": "Simple-VIN",
    "dijkstra": "Dijkstra",
    "gp-vin": "GS-VIN",
    "ha-vin": "HA-VIN",
    "convlstm-vin": "ConvLSTM-VIN",
    "dijkstra-predicted": "Dijkstra (LSTM forecast)",
    "td-oracle": "TD oracle",
    "dijkstra-true-map": "Dijkstra (true departure map)",
    "driver": "Driver (recorded)",
}
REFERENCE = "lstm-vin"
PERIODS = ("all", "peak", "offpeak")
METRICS = ("top1", "top2", "success", "saved", "td_saved", "regret")


def label(method: str) -> str:
    """Return the report's name of a method (the paper's where it has one)."""
    return LABELS.get(method, method)


def discover_vins(run: Path) -> dict[str, list[Path]]:
    """Return RUN/vin/<name>/ model directories by method ('lstm-vin-s2' -> 'lstm-vin')."""
    out: dict[str, list[Path]] = {}
    for d in sorted((run / "vin").glob("*/model.pt")):
        method = re.sub(r"-s\d+$", "", d.parent.name)
        out.setdefault(method, []).append(d.parent)
    return out


@dataclass
class PerCase:
    """One router instance's per-case and per-demonstration results (NaN where not scored)."""

    ok: np.ndarray
    saved: np.ndarray
    td_saved: np.ndarray
    regret: np.ndarray
    td_seconds: np.ndarray
    fallback_moves: int
    moves: int
    hit1: np.ndarray | None = None
    hit2: np.ndarray | None = None


@dataclass
class Harness:
    """The shared test cases and maps every router is scored on."""

    maps: TrafficMaps
    base: Triads
    cases: Cases
    gps: np.ndarray  # filled GPS maps of each slot: the eq. (14) map
    known: np.ndarray  # filled current maps (known at the start of a slot)
    score: np.ndarray  # the maps the oracle plans on: the truth (inf: blocked), else gps
    truth: np.ndarray | None  # the true maps (NaN: no true entry), where the run has them
    test_demos: np.ndarray
    split: str

    @property
    def cap(self) -> int:
        return 4 * max(self.maps.grid.rows, self.maps.grid.cols)

    def times(self, paths: list[np.ndarray], ok: np.ndarray, *, departure_map: bool) -> Any:
        c = self.cases
        kw: dict[str, Any] = {
            "slot_start": float(self.maps.slot_start[0]),
            "slot_s": float(self.maps.slot_s),
            "ok": ok,
        }
        if departure_map:
            return route_times(self.gps, paths, c.day, c.t0, fixed_slot=c.slot, **kw)
        if self.truth is None:
            return route_times(self.gps, paths, c.day, c.t0, **kw)
        return route_times(self.truth, paths, c.day, c.t0, backup=self.gps, **kw)

    @property
    def has_truth(self) -> bool:
        return self.truth is not None


def build_harness(run: Path, max_cases: int | None = None) -> tuple[Harness, dict[str, list[Path]]]:
    """Return the harness of RUN and its trained VINs by method."""
    vins = discover_vins(run)
    if not vins:
        raise RunError(f"{run}/vin has no trained model: run `cabbie train --run {run}` first")
    cfgs = [json.loads((d / "config.json").read_text()) for ds in vins.values() for d in ds]
    splits = {str(c.get("split", "days")) for c in cfgs}
    if len(splits) > 1:
        raise RunError(
            f"{run}/vin mixes models trained on different splits ({', '.join(sorted(splits))}); "
            "evaluate them in separate runs"
        )
    split = splits.pop()
    roles_from = next((str(c["forecast"]) for c in cfgs if c["kind"] == "double"), "ha")
    maps = TrafficMaps.load(run / "ttm.npz")
    base = load_triads(run, None, split=split, roles_from=roles_from)
    assert base.current is not None and base.fit_days is not None
    allowed = base.allowed.numpy()
    gps = fill_blanks(maps.ttm, base.fit_days, allowed)
    known = fill_blanks(base.current, base.fit_days, allowed)
    truth_path = run / "truth" / "ttm.npz"
    score, truth = gps, None
    if truth_path.exists():
        truth = TrafficMaps.load(truth_path).on_days(maps.day).astype(np.float64)
        # The oracle plans on the truth alone: a cell the truth blocks is no shortcut for it
        # (GPS lines cut across blocked cells; their filled entries are optimistic).
        score = np.where(np.isfinite(truth), truth, np.inf)
    cases = load_cases(run, maps, base.trip_role, max_cases=max_cases)
    if not len(cases):
        raise RunError(f"{run}: no test trips to evaluate on")
    test_demos = np.flatnonzero(base.demo_role == "test")
    h = Harness(maps, base, cases, gps, known, score, truth, test_demos, split)
    return h, vins


def score_router(h: Harness, router: Router) -> tuple[PerCase, list[np.ndarray]]:
    """Plan the cases with ``router``; return its timed routes (ratios: see ``relate``) and them."""
    c = h.cases
    paths = router.plan(c)
    ok = np.array(
        [
            len(p) > 0 and p[-1] == d and len(p) - 1 <= h.cap
            for p, d in zip(paths, c.dest, strict=True)
        ]
    )
    t14 = h.times(paths, ok, departure_map=True).seconds
    td = h.times(paths, ok, departure_map=False)
    with np.errstate(all="ignore"):
        saved = (c.real_s - t14) / c.real_s
    nan = np.full(len(c), np.nan)
    return PerCase(ok, saved, nan, nan, td.seconds, td.fallback_moves, td.moves), paths


def relate(r: PerCase, oracle: PerCase, driver: PerCase) -> None:
    """Fill in time-dependent saved time against the driver and regret against the oracle."""
    with np.errstate(all="ignore"):
        r.td_saved = (driver.td_seconds - r.td_seconds) / driver.td_seconds
        r.regret = (r.td_seconds - oracle.td_seconds) / oracle.td_seconds


def period_masks(h: Harness) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Return (test-case mask, test-demonstration mask) for all, peak and off-peak."""
    cp = h.cases.peak
    dp = peak_mask(h.maps.slot_start)[h.base.slot[h.test_demos]]
    return {
        "all": (np.ones(len(cp), dtype=bool), np.ones(len(dp), dtype=bool)),
        "peak": (cp, dp),
        "offpeak": (~cp, ~dp),
    }


def summarize(h: Harness, r: PerCase) -> dict[str, dict[str, float]]:
    """Return the router's metrics over all cases, peak and off-peak departures."""
    out = {}
    for period, (m, dm) in period_masks(h).items():
        ok = r.ok & m

        def mean(x: np.ndarray, ok: np.ndarray = ok) -> float:
            v = x[ok & np.isfinite(x)]
            return float(v.mean()) if len(v) else float("nan")

        out[period] = {
            "cases": int(m.sum()),
            "success": float(r.ok[m].mean()) if m.any() else float("nan"),
            "saved": mean(r.saved),
            "td_saved": mean(r.td_saved),
            "regret": mean(r.regret),
            "top1": float(r.hit1[dm].mean()) if r.hit1 is not None and dm.any() else float("nan"),
            "top2": float(r.hit2[dm].mean()) if r.hit2 is not None and dm.any() else float("nan"),
        }
    return out


def _routers(h: Harness, run: Path, vins: dict[str, list[Path]]) -> list[tuple[str, Router, Any]]:
    """Return (method, router, extra) for every router; extra: the VIN (model, triads) or maps."""
    slot0, slot_s = float(h.maps.slot_start[0]), float(h.maps.slot_s)
    out: list[tuple[str, Router, Any]] = [
        ("dijkstra", StaticDijkstra("dijkstra", h.known), h.known),
    ]
    fc = run / "forecast" / "lstm" / "forecast.npz"
    if h.split == "days" and fc.exists():
        pred = fill_blanks(np.load(fc)["pred"], h.base.fit_days, h.base.allowed.numpy())  # type: ignore[arg-type]
        out.append(("dijkstra-predicted", StaticDijkstra("dijkstra-predicted", pred), pred))
    if h.truth is not None:  # what Dijkstra could do with perfect knowledge of the departure
        out.append(("dijkstra-true-map", StaticDijkstra("dijkstra-true-map", h.score), h.score))
    typical = direction_medians(h.known)
    for method, dirs in vins.items():
        triads: Triads | None = None
        for d in dirs:
            model, cfg = load_vin(d)
            if triads is None:
                fc_name = str(cfg["forecast"]) if cfg["kind"] == "double" else None
                triads = load_triads(run, fc_name, split=h.split, roles_from=str(cfg["forecast"]))
            vin = VINRouter(d.name, model, triads, h.known, typical, slot0, slot_s)
            out.append((method, vin, (model, triads)))
    return out


def evaluate(
    run: Path, *, max_cases: int | None = None, progress: Progress | None = None
) -> dict[str, Any]:
    """Score every router of RUN; write RUN/report/ (results.json, report.md/html, figures)."""
    h, vins = build_harness(run, max_cases)
    slot0, slot_s = float(h.maps.slot_start[0]), float(h.maps.slot_s)
    oracle_r = TimeDependentOracle("td-oracle", h.score, slot0, slot_s)
    routers = _routers(h, run, vins)
    total = len(routers) + 2
    tick = progress or (lambda *_: None)
    tick("evaluate", 0, total)
    oracle, oracle_paths = score_router(h, oracle_r)
    driver, _ = score_router(h, RecordedDriver())
    relate(oracle, oracle, driver)
    relate(driver, oracle, driver)
    per: dict[str, list[PerCase]] = {"td-oracle": [oracle], "driver": [driver]}
    paths: dict[str, list[np.ndarray]] = {"td-oracle": oracle_paths, "driver": h.cases.driver}
    b, dm = h.base, h.test_demos
    for i, (method, router, extra) in enumerate(routers):
        tick("evaluate", i + 2, total)
        r, planned = score_router(h, router)
        relate(r, oracle, driver)
        if isinstance(router, VINRouter):
            model, triads = extra
            r.hit1, r.hit2 = topk_hits(model, triads, dm)
        else:
            r.hit1, r.hit2 = dijkstra_policy_hits(
                extra,
                b.allowed.numpy(),
                b.day[dm],
                b.slot[dm],
                b.row[dm],
                b.col[dm],
                b.dest[dm],
                b.action[dm],
            )
        per.setdefault(method, []).append(r)
        paths.setdefault(method, planned)
    tick("evaluate", total, total)
    results = _results(run, h, per, vins)
    from cabbie.evaluation.report import write_report

    write_report(run, h, results, per, paths)
    return results


def _results(
    run: Path, h: Harness, per: dict[str, list[PerCase]], vins: dict[str, list[Path]]
) -> dict[str, Any]:
    methods: dict[str, Any] = {}
    for method, runs in per.items():
        seeds = [summarize(h, r) for r in runs]
        methods[method] = {
            "label": label(method),
            "models": [d.name for d in vins.get(method, [])],
            "seeds": len(runs),
            "per_seed": seeds,
            **{
                period: {k: mean_std([s[period][k] for s in seeds]) for k in (*METRICS, "cases")}
                for period in PERIODS
            },
            "fallback_share": float(
                sum(r.fallback_moves for r in runs) / max(sum(r.moves for r in runs), 1)
            ),
        }
    ref = (
        REFERENCE
        if REFERENCE in per
        else next((m for m in per if m.endswith("-vin") and m != "simple-vin"), None)
    )
    boot: dict[str, Any] = {}
    if ref is not None:
        boot = {other: _bootstrap(h, per[ref], per[other]) for other in per if other != ref}
    return {
        "run": str(run),
        "split": h.split,
        "truth": h.has_truth,
        "cases": len(h.cases),
        "peak_cases": int(h.cases.peak.sum()),
        "test_demos": len(h.test_demos),
        "step_cap": h.cap,
        "reference": ref,
        "methods": methods,
        "bootstrap": boot,
        "paper": {
            k: dict(zip(("top1", "top2", "success", "saved"), v, strict=True))
            for k, v in PAPER.items()
        },
    }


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
