"""RUN/report/loop.md and loop.html (on roads loop-roads.*): the closed loop's table and the plot
of time saved vs share (one block list, written as Markdown and HTML by the evaluation report's
writers); on roads also the savings split by trip length and by peak / off-peak departure."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cabbie.evaluation.report import Block, to_html, to_markdown
from cabbie.routing.labels import label
from cabbie.run import Run
from cabbie.simulate.sumo.loop import BASELINES, EQUILIBRIUM, FREE_FLOW, SUMO

FIGURE = "loop_saved.png"
NAMES = {
    SUMO: "SUMO's own routing (current times)",
    EQUILIBRIUM: "equilibrium routes (as replayed)",
    FREE_FLOW: "free-flow shortest path",
}


def strategy_label(s: str) -> str:
    """Return the report's name of a strategy."""
    return NAMES.get(s, label(s))


def _saving(s: dict[str, Any] | None) -> str:
    """Return a saving with its interval, '-' where there is none."""
    if not s or s.get("diff") is None:
        return "-"
    return f"{s['diff']:+.0f} s [{s['lo']:+.0f}, {s['hi']:+.0f}] ({s['pct']:+.1f}%)"


def _roads(results: dict[str, Any]) -> bool:
    return results["config"].get("network") == "roads"


def loop_table(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Return the table: per strategy and share, trips, mean time, savings with intervals."""
    roads = _roads(results)
    last = "as planned (routes) / repairs per route" if roads else "in corridor (routes / km)"
    header = (
        ["strategy", "share", "trips", "mean (s)", "unfinished"]
        + [f"saved vs {b}" for b in BASELINES]
        + [last]
    )
    rows = []
    for r in results["rows"]:
        cells = [
            strategy_label(r["strategy"]),
            f"{r['share']:g}%",
            f"{r['trips']:,}",
            f"{r['mean_s']:.0f}" if r["mean_s"] is not None else "-",
            str(r["unfinished"]),
        ]
        cells += [_saving(r.get(f"saved_vs_{b}")) for b in BASELINES]
        if roads:
            ok, fixes = r.get("as_planned"), r.get("repairs_per_route")
            cells.append("-" if ok is None else f"{100 * ok:.0f}% / {fixes:.2f}")
        else:
            inside, km = r.get("in_corridor"), r.get("corridor_length")
            cells.append("-" if inside is None else f"{100 * inside:.0f}% / {100 * km:.0f}%")
        rows.append(cells)
    return header, rows


def split_table(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Return the savings against SUMO's routing per group (trip length, peak / off-peak)."""
    groups = ("short", "long", "peak", "off-peak")
    header = ["strategy", "share"] + [f"{g}: trips, saved vs SUMO" for g in groups]
    rows = []
    for r in results["rows"]:
        if r["strategy"] == SUMO or not r.get("by"):
            continue
        cells = [strategy_label(r["strategy"]), f"{r['share']:g}%"]
        for g in groups:
            b = r["by"].get(g) or {}
            cells.append(f"{b.get('trips', 0):,}: {_saving(b.get('saved_vs_sumo'))}")
        rows.append(cells)
    return header, rows


def plot_saved(results: dict[str, Any], path: Path) -> None:
    """Plot each strategy's time saved against SUMO's own routing (%, 95% interval) by share."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for s in results["strategies"]:
        if s == SUMO:
            continue
        rows = [r for r in results["rows"] if r["strategy"] == s and r.get("saved_vs_sumo")]
        rows = [r for r in rows if r["saved_vs_sumo"].get("pct") is not None]
        if not rows:
            continue
        share = np.array([r["share"] for r in rows])
        pct = np.array([r["saved_vs_sumo"]["pct"] for r in rows])
        scale = pct / np.array([r["saved_vs_sumo"]["diff"] or 1.0 for r in rows])
        lo = np.array([r["saved_vs_sumo"]["lo"] for r in rows]) * scale
        hi = np.array([r["saved_vs_sumo"]["hi"] for r in rows]) * scale
        ax.errorbar(share, pct, yerr=[pct - lo, hi - pct], marker="o", capsize=3,
                    label=strategy_label(s))  # fmt: skip
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set_xticks(results["config"]["shares"], [f"{p:g}%" for p in results["config"]["shares"]])
    ax.set_xlabel("share of the traffic routed by the strategy")
    ax.set_ylabel("travel time saved vs SUMO's own routing (%)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def loop_blocks(results: dict[str, Any], figure: str = FIGURE) -> list[Block]:
    """Return the report's blocks."""
    if _roads(results):
        return road_blocks(results, figure)
    c, w = results["config"], results["window"]
    hours = f"{w['start_s'] / 3600:g}-{w['end_s'] / 3600:g} h"
    return [
        ("h1", "Closed loop: cabbie's routes driven in the SUMO city"),
        (
            "p",
            f"Test days {results['days']}, {c['seeds']} seed(s), departures {hours} (simulated "
            f"to {w['stop_s'] / 3600:g} h). A share of the background vehicles departing then "
            "is routed by each strategy, the same trips under every one; everyone else keeps "
            "their equilibrium route. Saved = baseline's time - strategy's time, mean over the "
            "trips with a paired 95% bootstrap interval (positive: the strategy is faster). "
            "A trip still driving at the end counts until then (unfinished). In corridor: the "
            "share of a cabbie router's road routes that lie wholly in their grid route's "
            "cells, and the share of their length that does (the rest: the penalised fallback).",
        ),
        ("table", loop_table(results)),
        ("img", (figure, "travel time saved against SUMO's own routing, by share")),
        (
            "p",
            f"{results['simulated']} simulations run now ({results['sim_wall_s']:.0f} s of "
            f"simulation), the others kept from before; the loop's maps are scaled by "
            f"GPS / truth = {results['gps_scale']:.2f}.",
        ),
    ]


def road_blocks(results: dict[str, Any], figure: str) -> list[Block]:
    """Return the blocks of the loop on roads."""
    c, w = results["config"], results["window"]
    hours = f"{w['start_s'] / 3600:g}-{w['end_s'] / 3600:g} h"
    return [
        ("h1", "Closed loop on roads: cabbie's road routes driven in the SUMO city"),
        (
            "p",
            f"Test days {results['days']}, {c['seeds']} seed(s), departures {hours} (simulated "
            f"to {w['stop_s'] / 3600:g} h). A share of the background vehicles departing then "
            "(with both ends on RUN/roads) is routed by each strategy, the same trips under "
            "every one; everyone else keeps their equilibrium route. cabbie's routers plan on "
            "the road graph with the edges' mean travel times of the last 5 minutes (what SUMO's "
            "own routing is given) as their current map, plus their forecasts; both plan in the "
            "minute before departure and again every 5 minutes from the vehicle's next edge. "
            "They plan on the turns SUMO connects (RUN/roads/turns.parquet) and their routes "
            "are driven as planned; a turn SUMO has no connection for (a network without "
            "turns) is repaired (as planned: the share of routes that needed none). Saved = "
            "baseline's time - "
            "strategy's time, mean over trips, paired 95% bootstrap interval (positive: the "
            "strategy is faster); a trip still driving at the end counts until then.",
        ),
        ("table", loop_table(results)),
        ("h2", "Where the time goes: by trip length and departure"),
        (
            "p",
            f"Long: a free-flow fastest time of at least {_long_text(results)} (10 minutes, "
            "or the median trip's where that is shorter). Peak: departures in "
            "08-10 or 17-19. Saved against SUMO's own routing, as above.",
        ),
        ("table", split_table(results)),
        ("img", (figure, "travel time saved against SUMO's own routing, by share")),
        (
            "p",
            f"{results['simulated']} simulations run now ({results['sim_wall_s']:.0f} s of "
            "simulation), the others kept from before.",
        ),
    ]


def write_loop_report(run_dir: Path, results: dict[str, Any]) -> Path:
    """Write RUN/report/loop.md, loop.html and the figure (on roads loop-roads.*); return the
    HTML page's path."""
    out = Run(run_dir).report_dir
    out.mkdir(parents=True, exist_ok=True)
    name = "loop-roads" if _roads(results) else "loop"
    figure = "loop_roads_saved.png" if _roads(results) else FIGURE
    plot_saved(results, out / figure)
    blocks = loop_blocks(results, figure)
    (out / f"{name}.md").write_text(to_markdown(blocks))
    page = out / f"{name}.html"
    page.write_text(to_html(blocks, "cabbie closed loop"))
    return page


def _long_text(results: dict[str, Any]) -> str:
    """Return the long-trip threshold(s) of a roads loop, per share where they differ."""
    cuts = {k: v for k, v in (results.get("long_s") or {}).items() if v is not None}
    if not cuts:
        return "10 min"
    if len(set(cuts.values())) == 1:
        return f"{next(iter(cuts.values())) / 60:.1f} min"
    return ", ".join(f"{v / 60:.1f} min at {k}%" for k, v in cuts.items())
