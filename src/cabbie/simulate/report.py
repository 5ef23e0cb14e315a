"""The scenario report: does the built-in city make the prediction question real?

Writes RUN/report/scenario.md, scenario.json and figures:
- ``maps.png``: the traverse-time map (mean over the moves of each cell) every two hours of
  one day, truth vs GPS-built (like Fig. 4 of the paper);
- ``city.png``: the layout (roads, river, palace, parks, business districts);
- ``predictors.png``: relative error by slot of "copy the current slot" and of "mean of the same
  slot on the previous 4 days" as predictors of the next slot.
Numbers (over peak slots, 08:00-10:00 and 17:00-19:00, and off-peak):
- mean relative change of the true map from one slot to the next;
- relative error of the two predictors above (both on the truth);
- headroom: how much slower, on the true time-varying traffic, Dijkstra's route on the
  departure-time map is than the time-dependent optimum; and the drivers' own routes;
- GPS-built maps against the truth: coverage and relative error, for growing shares of trips.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from cabbie.db import connect
from cabbie.forecast.metrics import scores
from cabbie.graph import grid_graph, shortest_path, td_plan, time_routes
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.ttm import build_ttm
from cabbie.maps import PEAK_HOURS, TrafficMaps, peak_mask
from cabbie.run import write_json
from cabbie.simulate.files import CityRun
from cabbie.timezone import seconds_of_day

#: Days of history of the "historical average" predictor (the ``ha4`` entries of the report).
HA_DAYS = 4


def _rel(pred: np.ndarray, real: np.ndarray) -> float:
    return float(scores(pred, real)["rel_error"])


def predictor_errors(truth: np.ndarray, peak: np.ndarray) -> dict[str, Any]:
    """Return slot-to-slot change and the errors of copy-current and HA, by slot and by period."""
    d, s = truth.shape[:2]
    change = np.array([_rel(truth[:, k], truth[:, k + 1]) for k in range(s - 1)] + [np.nan])
    # Target: slot k+1 of day j (j >= HA_DAYS). Copy: slot k of the same day. HA: slot k+1 of
    # the previous HA_DAYS days.
    copy_err, ha_err = np.full(s, np.nan), np.full(s, np.nan)
    for k in range(1, s if d > HA_DAYS else 1):  # too few days: no target has a history
        real = truth[HA_DAYS:, k]
        copy_err[k] = _rel(truth[HA_DAYS:, k - 1], real)
        ha = np.stack([truth[j - HA_DAYS : j, k].mean(axis=0) for j in range(HA_DAYS, d)])
        ha_err[k] = _rel(ha, real)

    def period(x: np.ndarray, m: np.ndarray) -> float:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # too few days: NaN, no target
            return float(np.nanmean(x[m]))

    off = ~peak
    return {
        "slot_change_peak": period(change, peak),
        "slot_change_offpeak": period(change, off),
        "copy_current_error_peak": period(copy_err, peak),
        "copy_current_error_offpeak": period(copy_err, off),
        "ha4_error_peak": period(ha_err, peak),
        "ha4_error_offpeak": period(ha_err, off),
        "by_slot": {
            "change": change.tolist(),
            "copy_current": copy_err.tolist(),
            "ha4": ha_err.tolist(),
        },
    }


def headroom(run: Path, truth: TrafficMaps, n_cases: int = 300, seed: int = 0) -> dict[str, Any]:
    """Return how much slower Dijkstra on the departure map is than the time-dependent optimum,
    on the true maps, for peak-hour trips of the last days; and the drivers' own regret."""
    files = CityRun(run)
    trips = pq.read_table(files.truth_trips)
    t_dep = trips["depart"].cast("int64").to_numpy() / 1000
    sod = seconds_of_day(t_dep, truth.tz)
    # Departures inside the peak hours (peak_mask reads any seconds of day, not only slot starts).
    peak = peak_mask(sod)  # type: ignore[arg-type]
    day_idx = trips["day_index"].to_numpy()
    last_days = day_idx >= truth.ttm.shape[0] - 5
    cand = np.flatnonzero(peak & last_days & trips["reached"].to_numpy())
    rng = np.random.default_rng(seed)
    pick = rng.choice(cand, size=min(n_cases, len(cand)), replace=False)
    paths = pq.read_table(files.truth_paths)
    p_day, p_trip, p_node = (paths[c].to_numpy() for c in ("day_index", "trip", "node"))
    first_of_day = {int(d): int(np.flatnonzero(day_idx == d)[0]) for d in np.unique(day_idx)}

    g = grid_graph(truth.grid.rows, truth.grid.cols)
    start, slot_s = float(truth.slot_start[0]), float(truth.slot_s)

    def took(maps: np.ndarray, path: list[int] | np.ndarray, t0: float) -> float:
        one = [np.asarray(path)]
        return float(
            time_routes(g, maps[None], one, [0], [t0], slot_start=start, slot_s=slot_s).eta[0]
        )

    regret_dij, regret_drv, naive = [], [], []
    for i in pick:
        di, t0 = int(day_idx[i]), float(sod[i])
        maps = np.where(np.isfinite(truth.ttm[di]), truth.ttm[di], np.inf)
        o, dst = int(trips["origin"][i].as_py()), int(trips["dest"][i].as_py())
        one = np.zeros(1, dtype=np.int64)
        best = td_plan(g, maps[None], one, start, slot_s, one + o, np.array([t0]), one + dst)
        opt = took(maps, best[0], t0)
        dij = shortest_path(g, maps[int(truth.slot_of(t0))], o, dst)
        local_trip = i - first_of_day[di]
        sel = (p_day == di) & (p_trip == local_trip)
        regret_dij.append((took(maps, dij, t0) - opt) / opt)
        regret_drv.append((took(maps, p_node[sel], t0) - opt) / opt)
        naive.append(bool(trips["naive"][i].as_py()))
    rd, rv, nv = np.array(regret_dij), np.array(regret_drv), np.array(naive)
    return {
        "cases": len(pick),
        "dijkstra_departure_map_slower_mean": float(rd.mean()),
        "dijkstra_departure_map_slower_median": float(np.median(rd)),
        "dijkstra_share_over_5pct": float(np.mean(rd > 0.05)),
        "experienced_driver_slower_mean": float(rv[~nv].mean()) if (~nv).any() else None,
        "naive_driver_slower_mean": float(rv[nv].mean()) if nv.any() else None,
    }


def gps_vs_truth(
    run: Path, truth: TrafficMaps, shares: tuple[int, ...] = (1, 2, 4, 8)
) -> list[dict[str, Any]]:
    """Return coverage and relative error of GPS-built maps from 1/8, 2/8, 4/8, 8/8 of trips."""
    files = CityRun(run)
    m = files.read_manifest()
    cfg = IngestConfig.from_dict(m["config"])
    con = connect()
    valid = np.isfinite(truth.ttm)
    out = []
    for k in shares:
        maps = build_ttm(con, files.moves, truth.grid, cfg, where=f"trip_id % 8 < {k}")
        gps = maps.on_days(truth.day)
        has = np.isfinite(gps) & valid
        err = np.abs(gps[has] - truth.ttm[has]) / truth.ttm[has]
        out.append(
            {
                "share_of_trips": k / 8,
                "trips": None,
                "coverage": float(has.sum() / valid.sum()),
                "rel_error_mean": float(err.mean()),
                "rel_error_median": float(np.median(err)),
            }
        )
    trips = pq.read_metadata(files.trips).num_rows
    for row in out:
        row["trips"] = round(trips * row["share_of_trips"])
    return out


def figures(run: Path, truth: TrafficMaps, gps: np.ndarray, pred: dict[str, Any]) -> list[str]:
    """Draw the report's figures; return their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = CityRun(run)
    rep = files.report_dir
    rep.mkdir(parents=True, exist_ok=True)
    day = truth.ttm.shape[0] - 1
    hours = [8, 10, 12, 14, 16, 18]
    slots = truth.slot_of(np.array(hours) * 3600).tolist()
    # Mean over the moves with data (the paper sums all 8; GPS maps miss some, so a sum would
    # compare unlike things).
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # cells with no data: NaN, shown white
        summed_t = np.nanmean(truth.ttm[day], axis=1)  # [slot, row, col]
        summed_g = np.nanmean(np.where(np.isfinite(truth.ttm[day]), gps[day], np.nan), axis=1)
    city = np.load(files.truth_city)
    blocked = ~city["passable"]
    vmax = np.nanpercentile(summed_t[slots], 99)
    fig, axes = plt.subplots(2, len(hours), figsize=(3 * len(hours), 6.4), constrained_layout=True)
    for j, (h, s) in enumerate(zip(hours, slots, strict=True)):
        for i, (name, data) in enumerate((("truth", summed_t), ("GPS-built", summed_g))):
            img = np.where(blocked, np.nan, data[s])
            im = axes[i, j].imshow(img, cmap="magma_r", vmin=0, vmax=vmax)
            axes[i, j].set_title(f"{name} {h:02d}:00")
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
    fig.colorbar(im, ax=axes, shrink=0.7, label="mean traverse time of the moves with data (s)")
    fig.suptitle(f"Traverse-time maps, {truth.day[day]} (white: impassable or no data)")
    fig.savefig(rep / "maps.png", dpi=80)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.5, 5))
    layout = np.where(city["passable"], np.where(city["arterial"], 2, 1), 0).astype(float)
    ax.imshow(layout, cmap="Greys", vmin=0, vmax=2.5)
    ax.contour(city["business"], levels=3, colors="tab:red", linewidths=1)
    ax.set_title("built-in city: arterials (dark), blocked (white), business (red)")
    fig.savefig(rep / "city.png", dpi=80)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    x = (truth.slot_start / 3600).tolist()
    ax.plot(x, np.array(pred["by_slot"]["copy_current"]) * 100, label="copy the current slot")
    ax.plot(x, np.array(pred["by_slot"]["ha4"]) * 100, label="mean of the same slot, 4 prior days")
    ax.plot(x, np.array(pred["by_slot"]["change"]) * 100, ":", label="true change to next slot")
    for a, b in PEAK_HOURS:
        ax.axvspan(a, b, color="0.9")
    ax.set_xlabel("slot start (local hour)")
    ax.set_ylabel("mean relative error (%)")
    ax.legend()
    ax.set_title("Predicting the next slot's true map")
    fig.savefig(rep / "predictors.png", dpi=80)
    plt.close(fig)
    return ["maps.png", "city.png", "predictors.png"]


def scenario_report(run: Path) -> dict[str, Any]:
    """Compute the scenario report's numbers, draw its figures, write it; return the numbers."""
    files = CityRun(run)
    truth = TrafficMaps.load(files.truth_ttm)
    gps_maps = TrafficMaps.load(files.ttm)
    gps = gps_maps.on_days(truth.day)
    peak = truth.peak_slots()
    pred = predictor_errors(truth.ttm.astype(np.float64), peak)
    head = headroom(run, truth)
    fit = gps_vs_truth(run, truth)
    figs = figures(run, truth, gps, pred)
    numbers = {
        "predictors": {k: v for k, v in pred.items() if k != "by_slot"},
        "headroom": head,
        "gps_vs_truth": fit,
        "figures": figs,
    }
    write_json(files.scenario_json, {**numbers, "by_slot": pred["by_slot"]})
    files.scenario_md.write_text(_markdown(numbers))
    return numbers


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _markdown(n: dict[str, Any]) -> str:
    p, h = n["predictors"], n["headroom"]
    lines = [
        "# Built-in city: scenario report",
        "",
        "![maps](maps.png)",
        "",
        "| over slots | peak (08-10, 17-19) | off-peak |",
        "|---|---|---|",
        f"| mean relative change of the true map, slot to next slot | "
        f"{_pct(p['slot_change_peak'])} | {_pct(p['slot_change_offpeak'])} |",
        f"| error of 'copy the current slot' as the next slot | "
        f"{_pct(p['copy_current_error_peak'])} | {_pct(p['copy_current_error_offpeak'])} |",
        f"| error of 'mean of the same slot, previous 4 days' | "
        f"{_pct(p['ha4_error_peak'])} | {_pct(p['ha4_error_offpeak'])} |",
        "",
        "![predictors](predictors.png)",
        "",
        f"Headroom, {h['cases']} peak trips of the last 5 days, on the true time-varying maps: "
        "Dijkstra's route on the departure-time map is "
        f"{_pct(h['dijkstra_departure_map_slower_mean'])} "
        f"slower than the time-dependent optimum on average (median "
        f"{_pct(h['dijkstra_departure_map_slower_median'])}; over 5% slower for "
        f"{_pct(h['dijkstra_share_over_5pct'])} of trips). The experienced drivers' own routes: "
        f"{_pct(h['experienced_driver_slower_mean'])}; the naive drivers': "
        f"{_pct(h['naive_driver_slower_mean'])} (each driver perceives move times with his own "
        "noise, so some slack is by design).",
        "",
        "GPS-built maps against the truth (entries of all days and slots):",
        "",
        "| share of trips | trips | coverage | mean rel. error | median rel. error |",
        "|---|---|---|---|---|",
    ]
    for r in n["gps_vs_truth"]:
        lines.append(
            f"| {r['share_of_trips']:.3f} | {r['trips']:,} | {_pct(r['coverage'])} | "
            f"{_pct(r['rel_error_mean'])} | {_pct(r['rel_error_median'])} |"
        )
    lines += ["", "![city](city.png)", ""]
    return "\n".join(lines)
