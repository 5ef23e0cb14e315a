"""RUN/report/loop.md and loop.html: the closed loop's table and the plot of time saved vs share
(one block list, written as Markdown and HTML by the evaluation report's writers)."""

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


def loop_table(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Return the table: per strategy and share, trips, mean time, savings with intervals."""
    header = (
        ["strategy", "share", "trips", "mean (s)", "unfinished"]
        + [f"saved vs {b}" for b in BASELINES]
        + ["in corridor (routes / km)"]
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
        for b in BASELINES:
            s = r.get(f"saved_vs_{b}")
            cells.append(
                "-"
                if not s or s.get("diff") is None
                else f"{s['diff']:+.0f} s [{s['lo']:+.0f}, {s['hi']:+.0f}] ({s['pct']:+.1f}%)"
            )
        inside, km = r.get("in_corridor"), r.get("corridor_length")
        cells.append("-" if inside is None else f"{100 * inside:.0f}% / {100 * km:.0f}%")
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


def loop_blocks(results: dict[str, Any]) -> list[Block]:
    """Return the report's blocks."""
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
        ("img", (FIGURE, "travel time saved against SUMO's own routing, by share")),
        (
            "p",
            f"{results['simulated']} simulations run now ({results['sim_wall_s']:.0f} s of "
            f"simulation), the others kept from before; the loop's maps are scaled by "
            f"GPS / truth = {results['gps_scale']:.2f}.",
        ),
    ]


def write_loop_report(run_dir: Path, results: dict[str, Any]) -> Path:
    """Write RUN/report/loop.md, loop.html and the figure; return the HTML page's path."""
    out = Run(run_dir).report_dir
    out.mkdir(parents=True, exist_ok=True)
    plot_saved(results, out / FIGURE)
    blocks = loop_blocks(results)
    (out / "loop.md").write_text(to_markdown(blocks))
    page = out / "loop.html"
    page.write_text(to_html(blocks, "cabbie closed loop"))
    return page
