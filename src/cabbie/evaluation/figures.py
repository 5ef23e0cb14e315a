"""The evaluation report's figures (Matplotlib, Agg): maps, routes, regret by method."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from cabbie.evaluation.harness import Harness, PerCase


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _mean_over_moves(ttm: np.ndarray) -> np.ndarray:
    """Mean traverse time of the usable moves of each cell ([..., 8, R, C] -> [..., R, C])."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # cells with no data: NaN, drawn white
        return np.nanmean(np.where(np.isfinite(ttm), ttm, np.nan), axis=-3)


def fig4_maps(path: Path, h: Harness) -> str:
    """Traverse-time maps of the last test day every two hours: GPS-built, and truth if any."""
    plt = _plt()
    day = int(h.cases.day.max())
    n_slots = len(h.maps.slot_start)
    hours = [
        x
        for x in range(0, 24, 2)
        if h.maps.slot_start[0] <= x * 3600 < h.maps.slot_start[-1] + h.maps.slot_s
    ]
    slots = [int(s) for s in h.maps.slot_of(np.array(hours) * 3600)][:6] or [0]
    rows = [("GPS-built", _mean_over_moves(h.maps.ttm[day]))]
    if h.has_truth:
        rows.append(
            ("truth", _mean_over_moves(np.where(np.isfinite(h.score), h.score, np.nan)[day]))
        )
    vmax = np.nanpercentile(rows[-1][1][np.clip(slots, 0, n_slots - 1)], 99)
    fig, axes = plt.subplots(
        len(rows),
        len(slots),
        figsize=(3 * len(slots), 3.2 * len(rows)),
        squeeze=False,
        constrained_layout=True,
    )
    im = None
    for j, s in enumerate(slots):
        for i, (name, data) in enumerate(rows):
            im = axes[i, j].imshow(data[s], cmap="magma_r", vmin=0, vmax=vmax)
            start = int(h.maps.slot_start[s])
            axes[i, j].set_title(f"{name} {start // 3600:02d}:{start % 3600 // 60:02d}")
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
    fig.colorbar(im, ax=axes, shrink=0.7, label="mean traverse time of a cell's moves (s)")
    fig.suptitle(f"Traverse-time maps, {h.maps.day[day]} (white: no data)")
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


def fig7_routes(path: Path, h: Harness, per: dict[str, list[PerCase]]) -> str | None:
    """One peak test trip: every method's route (seed 0) over the departure's current map;
    returns the file name, or None when there is no such trip."""
    ref = next((m for m in ("lstm-vin", "gp-vin", "ha-vin", "simple-vin") if m in per), None)
    if ref is None or "dijkstra" not in per:
        return None
    paths = {method: runs[0].routes for method, runs in per.items()}
    c = h.cases
    ok = per[ref][0].ok & per["dijkstra"][0].ok & c.peak
    differs = np.array(
        [
            len(a) != len(b) or np.any(a != b)
            for a, b in zip(paths[ref], paths["dijkstra"], strict=True)
        ]
    )
    length = np.array([len(p) for p in c.driver])
    cand = np.flatnonzero(ok & differs) if (ok & differs).any() else np.flatnonzero(per[ref][0].ok)
    if not len(cand):
        return None
    i = int(cand[np.argmax(length[cand])])
    plt = _plt()
    grid = h.maps.grid
    fig, ax = plt.subplots(figsize=(7, 6.5))
    im = ax.imshow(_mean_over_moves(h.known.current[c.day[i], c.slot[i]]), cmap="magma_r")
    fig.colorbar(im, ax=ax, shrink=0.8, label="current map: mean traverse time (s)")
    styles = {
        "driver": ("k", "--"),
        "driver-true": ("k", ":"),
        "td-oracle": ("tab:green", "-"),
        "dijkstra": ("tab:blue", "-"),
    }
    for k, (method, ps) in enumerate(paths.items()):
        p = ps[i]
        if len(p) < 2:
            continue
        color, ls = styles.get(method, (f"C{(k + 3) % 10}", "-"))
        off = 0.08 * (k - len(paths) / 2)  # small offsets so shared stretches stay visible
        td = per[method][0].td_seconds[i]
        rows, cols = grid.cell(p)
        ax.plot(
            cols + off,
            rows + off,
            ls,
            color=color,
            lw=2,
            label=f"{method} ({td / 60:.1f} min)" if np.isfinite(td) else method,
        )
    (o_row, o_col), (d_row, d_col) = grid.cell(c.origin[i]), grid.cell(c.dest[i])
    ax.plot(o_col, o_row, "o", color="white", mec="k", ms=10)
    ax.plot(d_col, d_row, "*", color="white", mec="k", ms=14)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.25, 1))
    t0 = int(c.t0[i])
    ax.set_title(
        f"trip {c.trip_id[i]}, {h.maps.day[c.day[i]]} {t0 // 3600:02d}:{t0 % 3600 // 60:02d} "
        "(times: TD scoring)"
    )
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return path.name


def regret_bars(path: Path, results: dict[str, Any]) -> str:
    """Time-dependent regret against the oracle, peak and off-peak, mean ± std over seeds."""
    plt = _plt()
    methods = [m for m in results["methods"] if m != "td-oracle"]
    x = np.arange(len(methods))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(methods)), 4))
    for k, period in enumerate(("peak", "offpeak")):
        mean = [100 * results["methods"][m][period]["regret"]["mean"] for m in methods]
        std = [100 * results["methods"][m][period]["regret"]["std"] for m in methods]
        ax.bar(x + (k - 0.5) * 0.38, mean, 0.38, yerr=std, label=period)
    ax.set_xticks(x, [results["methods"][m]["label"] for m in methods], rotation=30, ha="right")
    ax.set_ylabel("regret vs time-dependent oracle (%)")
    ax.legend()
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return path.name
