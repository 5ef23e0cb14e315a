"""RUN/report/: report.md and report.html from one list of blocks, results.json, figures, and
routes.parquet (every router instance's route of every test case, ``routes_table``)."""

from __future__ import annotations

import html
import math
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cabbie.evaluation.figures import fig4_maps, fig7_routes, regret_bars
from cabbie.evaluation.harness import Harness, PerCase
from cabbie.evaluation.kinds import KINDS, SUCCESS_SLACK, by_kind, method_kind, recommended
from cabbie.evaluation.scoring import CAUSES, CORRIDOR_CELLS, WANDER_MOVES, WANDER_SHARE
from cabbie.forecast.job import TABLE_HEADER, TABLE_NOTE, table_rows
from cabbie.routing.labels import label
from cabbie.run import Run, RunError, write_json, write_parquet
from cabbie.vin.plots import FIG5

Block = tuple[
    str, Any
]  # ("h1" | "h2" | "p", text), ("table", (header, rows)), ("img", (file, alt))
MAIN_ROWS = ("lstm-vin", "simple-vin", "dijkstra", "gp-vin")
#: The answer table: the recommended router, the paper's methods (Dijkstra among them), and the
#: strongest classical baseline, where the run has it.
ANSWER_ROWS = (*MAIN_ROWS, "maxent-irl")
COLUMNS = {
    "top1": "top-1",
    "top2": "top-2",
    "success": "success rate",
    "saved": "saved time rate (eq. 14)",
    "td_saved": "TD saved time vs driver",
    "regret": "TD regret vs oracle",
}
#: The distribution table: results.json key -> column (per period, every method).
DIST_COLUMNS = {
    "success": "success",
    "reached": "reached",
    "blocked": "blocked move",
    "revisit": "revisits a cell",
    "regret": "regret mean",
    "regret_median": "median",
    "regret_p90": "p90",
    "regret_p99": "p99",
    "regret_over_25": "regret > 25%",
}
ROUTES = "routes.parquet"
ROUTES_SCHEMA = pa.schema(
    [
        ("method", pa.string()),
        ("model", pa.string()),
        ("trip_id", pa.int64()),
        ("day", pa.date32()),
        ("depart_utc", pa.timestamp("ms", tz="UTC")),
        ("cells", pa.list_(pa.int64())),
        ("success", pa.bool_()),
        ("blocked", pa.bool_()),
        ("td_seconds", pa.float64()),
        ("regret", pa.float64()),
    ]
)


def answer_table(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Return the report's first table: the recommended router beside the paper's methods
    (Dijkstra among them) and MaxEnt IRL (``ANSWER_ROWS``): success, TD regret mean and p90,
    top-1, and the recommended router's paired difference in regret where the evaluation
    computed it (when it is the reference)."""
    best = recommended(results)
    ref = results.get("reference")
    header = ["method", "success", "TD regret mean", "p90", "top-1"]
    paired = best is not None and best == ref and bool(results.get("bootstrap"))
    if paired:
        header.append(f"{results['methods'][best]['label']} minus it (regret, 95% CI)")
    rows = []
    for method in dict.fromkeys([*([best] if best else []), *ANSWER_ROWS]):
        m = results["methods"].get(method)
        if m is None and method not in MAIN_ROWS:
            continue  # MaxEnt IRL where it was not fitted
        if m is None:
            rows.append([label(method), "not run", "-", "-", "-", *(["-"] if paired else [])])
            continue
        name = f"{m['label']} (recommended)" if method == best else m["label"]
        p = m["all"]
        row = [name, pct(p["success"]), pct(p["regret"]), pct(p["regret_p90"], std=False)]
        row.append(pct(p["top1"]))
        if paired:
            b = results["bootstrap"].get(method, {}).get("all", {}).get("regret")
            row.append(_ci(b) if method != best else "-")
        rows.append(row)
    return header, rows


def _ci(d: dict[str, float] | None) -> str:
    """Return a paired difference as '+1.23 [+0.45, +2.01]' points, '-' where undefined."""
    if not d or not math.isfinite(d["diff"]):
        return "-"
    return f"{100 * d['diff']:+.2f} [{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}]"


def pct(x: dict[str, float] | float | None, *, std: bool = True) -> str:
    """Return 'mean ± std %' of a mean_std dict (or a plain fraction); '-' where undefined."""
    if x is None:
        return "-"
    if isinstance(x, dict):
        m, s, n = x["mean"], x["std"], x["n"]
        if n == 0 or not math.isfinite(m):
            return "-"
        return f"{100 * m:.1f} ± {100 * s:.1f}%" if std and n > 1 else f"{100 * m:.1f}%"
    return f"{100 * x:.1f}%" if math.isfinite(x) else "-"


def main_table(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Return the paper's Table IV layout: ours beside the published numbers."""
    header = ["method", "seeds"]
    for k in ("top1", "top2", "success", "saved"):
        header += [COLUMNS[k], "paper"]
    rows = []
    for method in MAIN_ROWS:
        m = results["methods"].get(method)
        paper = results["paper"][method]
        row = [label(method), str(m["seeds"]) if m else "0"]
        for k in ("top1", "top2", "success", "saved"):
            ours = pct(m["all"][k]) if m else "not run"
            p = paper[k]
            row += [ours, "-" if p is None else f"{p:.1f}%"]
        rows.append(row)
    return header, rows


def extended_table(results: dict[str, Any], period: str) -> tuple[list[str], list[list[str]]]:
    """Return every method's metrics over one period (all, peak, offpeak)."""
    header = ["method", "kind", "seeds", "cases", *COLUMNS.values(), "TD moves on GPS maps"]
    rows = []
    for method, m in by_kind(results):
        p = m[period]
        rows.append(
            [m["label"], KINDS[method_kind(method, m)], str(m["seeds"])]
            + [f"{int(p['cases']['mean']):,}"]
            + [pct(p[k]) for k in COLUMNS]
            + [pct(m["fallback_share"])]
        )
    return header, rows


def distribution_table(results: dict[str, Any], period: str) -> tuple[list[str], list[list[str]]]:
    """Return every method's route distribution over one period: success, blocked and revisit
    shares, regret mean, median, p90, p99 and share above 25% (means over seeds)."""
    header = ["method", "kind", "seeds", *DIST_COLUMNS.values()]
    rows = [
        [m["label"], KINDS[method_kind(method, m)], str(m["seeds"])]
        + [pct(m[period][k], std=False) for k in DIST_COLUMNS]
        for method, m in by_kind(results)
    ]
    return header, rows


#: The report's words for the causes of regret (``scoring.CAUSES``).
CAUSE_NAMES = {"wander": "wanders", "corridor": "wrong corridor", "near": "near the oracle's"}


def causes_table(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Return every method's regret decomposition over all trips: the blocked share, then per
    cause (wandering, a wrong corridor, near the oracle's route) its share of the scored
    routes and its part of the mean regret (means over seeds)."""
    header = ["method", "blocked (fails)", "mean regret"]
    for c in CAUSES:
        header += [f"{CAUSE_NAMES[c]}: routes", f"{CAUSE_NAMES[c]}: regret"]
    rows = []
    for _, m in by_kind(results):
        p = m["all"]
        if "wander" not in p:  # results of an older evaluation
            continue
        row = [m["label"], pct(p["blocked"], std=False), pct(p["regret"], std=False)]
        for c in CAUSES:
            row += [pct(p[c], std=False), pct(p[f"regret_{c}"], std=False)]
        rows.append(row)
    return header, rows


def bootstrap_table(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Return reference-minus-method differences with 95% paired bootstrap intervals."""
    header = ["vs", "period", "top-1", "saved time rate (eq. 14)", "TD saved time", "TD regret"]
    rows = []
    for other, by_period in results["bootstrap"].items():
        for period, b in by_period.items():
            rows.append(
                [
                    results["methods"][other]["label"],
                    period,
                    _ci(b.get("top1")),
                    _ci(b["saved"]),
                    _ci(b["td_saved"]),
                    _ci(b["regret"]),
                ]
            )
    return header, rows


def to_markdown(blocks: list[Block]) -> str:
    """Return the blocks as Markdown."""
    out = []
    for kind, body in blocks:
        if kind in ("h1", "h2"):
            out.append(("# " if kind == "h1" else "## ") + body)
        elif kind == "p":
            out.append(body)
        elif kind == "table":
            header, rows = body
            out.append(
                "\n".join(
                    ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                    + ["| " + " | ".join(r) + " |" for r in rows]
                )
            )
        elif kind == "img":
            out.append(f"![{body[1]}]({body[0]})")
    return "\n\n".join(out) + "\n"


def to_html(blocks: list[Block], title: str) -> str:
    """Return the blocks as one self-contained HTML page (figures linked beside it)."""
    e = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>{e(title)}</title><style>body{{font-family:sans-serif;max-width:1200px;"
        "margin:2em auto;line-height:1.4}table{border-collapse:collapse;margin:1em 0}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}"
        "td:first-child,th:first-child{text-align:left}img{max-width:100%}</style></head><body>",
    ]
    for kind, body in blocks:
        if kind in ("h1", "h2"):
            parts.append(f"<{kind}>{e(body)}</{kind}>")
        elif kind == "p":
            parts.append(f"<p>{e(body)}</p>")
        elif kind == "table":
            header, rows = body
            parts.append(
                "<table><tr>"
                + "".join(f"<th>{e(h)}</th>" for h in header)
                + "</tr>"
                + "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows)
                + "</table>"
            )
        elif kind == "img":
            parts.append(f"<figure><img src='{e(body[0])}' alt='{e(body[1])}'></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(
    run: Run,
    h: Harness,
    results: dict[str, Any],
    per: dict[str, list[PerCase]],
    *,
    out: Path | None = None,
) -> list[Block]:
    """Write results.json, routes.parquet, report.md, report.html and figures into ``out``
    (default RUN/report); return the blocks."""
    out = out or run.report_dir
    out.mkdir(parents=True, exist_ok=True)
    write_parquet(routes_table(h, per), out / ROUTES)
    figs = {
        "fig4": fig4_maps(out / "fig4_maps.png", h),
        "fig7": fig7_routes(out / "fig7_routes.png", h, per),
        "regret": regret_bars(out / "regret.png", results),
    }
    for name, src in (
        ("fig5_vin.png", run.vin_dir(results["reference"] or "simple-vin") / FIG5),
        ("fig6_prediction.png", run.forecast_dir("lstm") / "fig6.png"),
    ):
        if src.exists():
            shutil.copyfile(src, out / name)
            figs[name] = name
    results["figures"] = [v for v in figs.values() if v]
    write_json(out / run.results.name, results)
    blocks = report_blocks(run, results, figs)
    (out / "report.md").write_text(to_markdown(blocks))
    (out / "report.html").write_text(to_html(blocks, f"cabbie evaluation: {run.root}"))
    return blocks


def routes_table(h: Harness, per: dict[str, list[PerCase]]) -> pa.Table:
    """Return every router instance's route of every test case (``ROUTES_SCHEMA``): cells as
    ``row * cols + col``, TD seconds and regret NaN where the route failed or was blocked."""
    c = h.cases
    runs = [r for rs in per.values() for r in rs]
    methods = [m for m, rs in per.items() for _ in rs]
    n = len(c)
    cells = pa.array([np.asarray(p, dtype=np.int64) for r in runs for p in r.routes])
    columns = {
        "method": pa.array(np.repeat(methods, n).tolist(), pa.string()),
        "model": pa.array(np.repeat([r.model for r in runs], n).tolist(), pa.string()),
        "trip_id": pa.array(np.tile(c.trip_id, len(runs)), pa.int64()),
        "day": pa.array(np.tile(h.maps.day[c.day], len(runs)), pa.date32()),
        "depart_utc": pa.array(np.tile(c.start, len(runs)), pa.timestamp("ms", tz="UTC")),
        "cells": cells.cast(pa.list_(pa.int64())),
        "success": pa.array(_stack(runs, lambda r: r.success), pa.bool_()),
        "blocked": pa.array(_stack(runs, lambda r: r.blocked), pa.bool_()),
        "td_seconds": pa.array(_stack(runs, lambda r: r.td_seconds), pa.float64()),
        "regret": pa.array(_stack(runs, lambda r: r.regret), pa.float64()),
    }
    return pa.table(columns, schema=ROUTES_SCHEMA)


def _stack(runs: list[PerCase], get: Callable[[PerCase], np.ndarray]) -> np.ndarray:
    """Return ``get(r)`` of every run, one after another (empty if there is none)."""
    return np.concatenate([get(r) for r in runs]) if runs else np.zeros(0)


def report_blocks(run: Run, results: dict[str, Any], figs: dict[str, str | None]) -> list[Block]:
    """Return the report's content."""
    r = results
    where = "the built-in city's true maps" if r["truth"] else "the GPS-built maps"
    split = (
        "test days (the run's split)" if r["split"] == "days" else "test taxis (taxis split by id)"
    )
    blocks: list[Block] = [
        ("h1", "cabbie evaluation: routes learned from experienced drivers"),
        *answer_blocks(r),
        ("h2", "The details"),
        (
            "p",
            f"Run {run.root}: {r['cases']:,} test trips of the {split} ({r['peak_cases']:,} "
            f"departing in a peak slot), {r['test_demos']:,} test demonstrations; step cap "
            f"{r['step_cap']} moves. Mean ± standard deviation over the training seeds of each "
            "model (a single seed shows no ±).",
        ),
        *_external_blocks(r),
        ("h2", "Table IV: our numbers beside the paper's (Beijing taxis)"),
        ("table", main_table(r)),
        (
            "p",
            "Top-1 / top-2: share of test demonstrations where the driver's move is the "
            "method's first (first two) choice; Dijkstra is read as a policy (actions ranked "
            "by move time plus remaining shortest time), which the paper does not report. "
            "Success: the route reaches the destination within the step cap and takes no "
            "blocked move (the paper's success is only the first: 'reached' below). Saved "
            "time rate, eq. (14): (recorded duration - route time) / recorded duration over "
            "the trips that reached, as the paper, the route timed on the departure slot's "
            "own map for every move (the paper's TTM invariant assumption); it compares a map "
            "estimate with a GPS duration, so it is not a saving anyone would see on the road.",
        ),
        ("h2", "Every method, scored on the traffic it meets"),
        (
            "p",
            f"TD saved time vs driver: the route and the driver's own route both timed on "
            f"{where} of the slots they pass through, (T_driver - T) / T_driver. TD regret: "
            "(T - T_oracle) / T_oracle against the time-dependent fastest route on those "
            "same maps. Blank GPS entries are filled with the fitting days' median of that "
            "slot, direction and cell, else the direction's median. Success: the route "
            f"reaches the destination and takes no {_blocked_words(r)}; a route that does is "
            "a failure in every time-dependent column (no fallback map times it). The last "
            "column is the share of timed moves that still used the filled GPS map (with "
            "truth: moves on a day the truth does not cover).",
        ),
    ]
    periods = (("all", "all trips"), ("peak", "peak departures"), ("offpeak", "off-peak"))
    for period, name in periods:
        blocks += [("p", f"{name}:"), ("table", extended_table(r, period))]
    blocks += [
        ("h2", "How the routes are distributed"),
        ("p", _distribution_note(r)),
    ]
    for period, name in periods:
        blocks += [("p", f"{name}:"), ("table", distribution_table(r, period))]
    blocks += [
        ("h2", "Where the regret goes"),
        (
            "p",
            "All trips. A route that takes a blocked move fails (first column); the regret of "
            "the others is put down to one cause each: it wanders (more moves than the "
            f"oracle's route by {WANDER_SHARE:.0%} plus {WANDER_MOVES}), else it takes a wrong "
            f"corridor (a cell more than {CORRIDOR_CELLS} cell from every cell of the oracle's "
            "route), else it stays near the oracle's route. Per cause: its share of the "
            "scored routes and its part of the mean regret (the parts add up to the mean).",
        ),
        ("table", causes_table(r)),
    ]
    if r["bootstrap"]:
        ref = r["methods"][r["reference"]]["label"]
        blocks += [
            ("h2", f"{ref} against each method: paired bootstrap"),
            (
                "p",
                f"{ref} minus the method, in percentage points, 95% interval from 2,000 paired "
                "resamples of the test cases (per-case values averaged over seeds; for regret, "
                "lower is better, so a negative difference favours the reference).",
            ),
            ("table", bootstrap_table(r)),
        ]
    if figs.get("regret"):
        blocks.append(("img", (figs["regret"], "time-dependent regret by method")))
    blocks += _prediction_blocks(run)
    captions = (
        ("fig4", "Fig. 4: traverse-time maps of one test day"),
        ("fig5_vin.png", "Fig. 5: reward and learned value maps, with a planned route"),
        ("fig6_prediction.png", "Fig. 6: predicted and real traverse times"),
        ("fig7", "Fig. 7: the routes of each method against the driver's, one test trip"),
    )
    blocks.append(("h2", "Figures"))
    for key, cap in captions:
        if figs.get(key):
            blocks += [("p", cap), ("img", (str(figs[key]), cap))]
    return blocks


def answer_blocks(results: dict[str, Any]) -> list[Block]:
    """Return the report's opening: which router to use, beside the paper's and Dijkstra."""
    best = recommended(results)
    if best is None:
        return [("p", "No deployable router was scored: nothing to recommend.")]
    m = results["methods"][best]
    where = "the true maps" if results["truth"] else "the GPS-built maps"
    hindsight = [
        r["label"] for k, r in results["methods"].items() if method_kind(k, r) == "hindsight"
    ]
    apart = (
        f" Hindsight methods ({', '.join(hindsight)}) read the truth or the very trips they "
        "are scored on: bounds, never recommended; the tables below list them apart."
        if hindsight
        else ""
    )
    return [
        ("h2", f"The answer: {m['label']}"),
        (
            "p",
            f"Recommended: {m['label']}, of the deployable routers whose success is within "
            f"{SUCCESS_SLACK:.0%} of the best the one with the lowest time-dependent regret: "
            f"{pct(m['all']['regret'])} slower than the fastest route on {where} of the slots "
            f"each trip meets, {pct(m['all']['regret_p90'], std=False)} at the 90th "
            f"percentile, {pct(m['all']['success'])} of routes succeed "
            f"({results['cases']:,} test trips).{apart}",
        ),
        ("table", answer_table(results)),
        (
            "p",
            "Success: the route reaches the destination and takes no "
            f"{_blocked_words(results)}. TD regret: (T - T_oracle) / T_oracle, the route and the "
            "oracle's timed on the maps of the slots they pass through, over the routes that "
            "succeed. Top-1: the share of test demonstrations where the driver's move is the "
            "router's first choice.",
        ),
    ]


def _blocked_words(results: dict[str, Any]) -> str:
    """Return what a blocked move is under the run's rule, in words."""
    if results.get("blocked_rule") == "truth":
        return "move the truth blocks (no true entry: a river, a palace)"
    return "move never seen in the run's GPS data"


def _distribution_note(results: dict[str, Any]) -> str:
    """Return the distribution table's caption (with the true paths' coverage, if any)."""
    note = (
        "Per method, each statistic computed per seed, then averaged over seeds. Success: "
        "reaches the destination within the step cap and takes no blocked move; reached: "
        "within the cap, blocked or not; blocked move: reached through a "
        f"{_blocked_words(results)}; revisits a cell: the route enters a cell twice (all "
        "routes). Regret mean, median, p90, p99 and the share above 25% are over the routes "
        "scored (successful, and the oracle's too)."
    )
    tp = results.get("true_paths")
    if tp:
        note += (
            f" Driver (true path): the cells the simulated driver actually drove "
            f"(truth/paths.parquet), {tp['mapped']:,} test trips mapped to their true path, "
            f"{tp['unmapped']:,} not (counted as failures)."
        )
    return note


def _external_blocks(r: dict[str, Any]) -> list[Block]:
    """Return the note on an external evaluation's trips (``evaluation.external``), if any."""
    ext = r.get("external")
    if not ext:
        return []
    return [
        (
            "p",
            f"External input {ext['run']}: other vehicles' fixes ingested with this run's "
            f"settings; its maps are not used (routes are planned and timed on the run's). Of "
            f"its {ext['trips']:,} trips, {ext['on_test_days']:,} fall on the run's test days, "
            f"{ext['on_other_days_of_the_run']:,} on the run's other days and "
            f"{ext['on_days_without_maps']:,} on days the run has no maps for (left out).",
        )
    ]


def _prediction_blocks(run: Run) -> list[Block]:
    try:
        rows = table_rows(run.root)
    except RunError:
        return []
    return [
        ("h2", "Table II: next-slot traffic prediction, test days"),
        ("table", (list(TABLE_HEADER), rows)),
        ("p", TABLE_NOTE),
    ]
