"""The evaluation report's figures (Matplotlib, Agg): maps, routes, regret by method.

Maps and routes are drawn on lon/lat axes (the grid's box, equal distances in both directions)
with the outline of the city's area: the passable cells where the run has the truth, else the
cells its GPS data ever moved through (for a real city, roughly its streets' extent).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from cabbie.evaluation.harness import Harness, PerCase
from cabbie.evaluation.kinds import by_kind, method_kind
from cabbie.grid import Grid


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


def _extent(grid: Grid) -> tuple[float, float, float, float]:
    """Return the grid's box as imshow's extent (row 0 is the northern edge: origin upper)."""
    return (grid.min_lon, grid.max_lon, grid.min_lat, grid.max_lat)


def _area(h: Harness) -> tuple[np.ndarray, str]:
    """Return the city's area as a [R, C] mask, and its name in the figures' words."""
    if h.truth is not None:
        return np.asarray(np.isfinite(h.truth).any(axis=(0, 1, 2))), "passable cells"
    return np.asarray(h.known.allowed.any(axis=0)), "cells the GPS data moved through"


def _geo(
    ax: Any, grid: Grid, area: np.ndarray, *, ticks: bool = True, color: str = "tab:cyan"
) -> None:
    """Put ``ax`` on lon/lat axes (a degree of longitude as long as it is on the ground) and draw
    the outline of ``area`` (a [R, C] mask of cells) in ``color``."""
    ax.set_xlim(grid.min_lon, grid.max_lon)
    ax.set_ylim(grid.min_lat, grid.max_lat)
    ax.set_aspect(1 / math.cos(math.radians((grid.min_lat + grid.max_lat) / 2)))
    if area.any() and not area.all():
        # Contours of the mask on a grid one cell wider, so the outline closes at the box's edge.
        padded = np.pad(area.astype(float), 1)
        rows, cols = np.arange(-1, grid.rows + 1), np.arange(-1, grid.cols + 1)
        lon, lat = grid.cell_center(*np.meshgrid(rows, cols, indexing="ij"))
        ax.contour(lon, lat, padded, levels=[0.5], colors=color, linewidths=1.2)
    if ticks:
        ax.set_xlabel("lon")
        ax.set_ylabel("lat")
        ax.tick_params(labelsize=7)
    else:
        ax.set_xticks([])
        ax.set_yticks([])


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
    grid = h.maps.grid
    area, area_name = _area(h)
    for j, s in enumerate(slots):
        for i, (name, data) in enumerate(rows):
            ax = axes[i, j]
            im = ax.imshow(data[s], cmap="magma_r", vmin=0, vmax=vmax, extent=_extent(grid))
            start = int(h.maps.slot_start[s])
            ax.set_title(f"{name} {start // 3600:02d}:{start % 3600 // 60:02d}")
            _geo(ax, grid, area, ticks=i == len(rows) - 1 and j == 0)
    fig.colorbar(im, ax=axes, shrink=0.7, label="mean traverse time of a cell's moves (s)")
    fig.suptitle(
        f"Traverse-time maps, {h.maps.day[day]} (white: no data; outline: the {area_name})"
    )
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
    current = _mean_over_moves(h.known.current[c.day[i], c.slot[i]])
    im = ax.imshow(current, cmap="magma_r", extent=_extent(grid))
    area, area_name = _area(h)
    _geo(ax, grid, area, color="white")  # the routes take the colour cycle's cyan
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
        lon, lat = grid.cell_center(*grid.cell(p))
        ax.plot(
            lon + off * (grid.max_lon - grid.min_lon) / grid.cols,
            lat - off * (grid.max_lat - grid.min_lat) / grid.rows,
            ls,
            color=color,
            lw=2,
            label=f"{method} ({td / 60:.1f} min)" if np.isfinite(td) else method,
        )
    (o_lon, o_lat), (d_lon, d_lat) = (
        grid.cell_center(*grid.cell(x)) for x in (c.origin[i], c.dest[i])
    )
    ax.plot(o_lon, o_lat, "o", color="white", mec="k", ms=10)
    ax.plot(d_lon, d_lat, "*", color="white", mec="k", ms=14)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.25, 1))
    t0 = int(c.t0[i])
    ax.set_title(
        f"trip {c.trip_id[i]}, {h.maps.day[c.day[i]]} {t0 // 3600:02d}:{t0 % 3600 // 60:02d} "
        f"(times: TD scoring; white outline: the {area_name})",
        fontsize=9,
    )
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return path.name


def regret_bars(path: Path, results: dict[str, Any]) -> str:
    """Time-dependent regret against the oracle, peak and off-peak, mean ± std over seeds: the
    deployable routers first, then the hindsight ones (hatched) and the drivers' records."""
    plt = _plt()
    rows = [(m, r) for m, r in by_kind(results) if m != "td-oracle"]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows)), 4))
    hatch = ["//" if method_kind(m, r) == "hindsight" else "" for m, r in rows]
    for k, period in enumerate(("peak", "offpeak")):
        mean = [100 * r[period]["regret"]["mean"] for _, r in rows]
        std = [100 * r[period]["regret"]["std"] for _, r in rows]
        bars = ax.bar(x + (k - 0.5) * 0.38, mean, 0.38, yerr=std, label=period)
        for bar, h in zip(bars, hatch, strict=True):
            bar.set_hatch(h)
    names = [
        r["label"] + (" (hindsight)" if h else "") for (_, r), h in zip(rows, hatch, strict=True)
    ]
    ax.set_xticks(x, names, rotation=30, ha="right")
    ax.set_ylabel("regret vs time-dependent oracle (%)")
    ax.legend()
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return path.name
