"""RUN/report/: report.md and report.html from one list of blocks, results.json, figures."""

from __future__ import annotations

import html
import math
import shutil
from typing import Any

import numpy as np

from cabbie.evaluation.figures import fig4_maps, fig7_routes, regret_bars
from cabbie.evaluation.harness import Harness, PerCase, label
from cabbie.forecast.job import TABLE_HEADER, TABLE_NOTE, table_rows
from cabbie.run import Run, RunError, write_json
from cabbie.vin.plots import FIG5

Block = tuple[
    str, Any
]  # ("h1" | "h2" | "p", text), ("table", (header, rows)), ("img", (file, alt))
MAIN_ROWS = ("lstm-vin", "simple-vin", "dijkstra", "gp-vin")
COLUMNS = {
    "top1": "top-1",
    "top2": "top-2",
    "success": "success rate",
    "saved": "saved time rate (eq. 14)",
    "td_saved": "TD saved time vs driver",
    "regret": "TD regret vs oracle",
}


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
    header = ["method", "seeds", "cases", *COLUMNS.values(), "TD moves on GPS maps"]
    rows = []
    for m in results["methods"].values():
        p = m[period]
        rows.append(
            [m["label"], str(m["seeds"]), f"{int(p['cases']['mean']):,}"]
            + [pct(p[k]) for k in COLUMNS]
            + [pct(m["fallback_share"])]
        )
    return header, rows


def bootstrap_table(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Return reference-minus-method differences with 95% paired bootstrap intervals."""
    header = ["vs", "period", "top-1", "saved time rate (eq. 14)", "TD saved time", "TD regret"]
    rows = []

    def ci(d: dict[str, float] | None) -> str:
        if not d or not math.isfinite(d["diff"]):
            return "-"
        return f"{100 * d['diff']:+.2f} [{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}]"

    for other, by_period in results["bootstrap"].items():
        for period, b in by_period.items():
            rows.append(
                [
                    results["methods"][other]["label"],
                    period,
                    ci(b.get("top1")),
                    ci(b["saved"]),
                    ci(b["td_saved"]),
                    ci(b["regret"]),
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
    paths: dict[str, list[np.ndarray]],
) -> list[Block]:
    """Write RUN/report/results.json, report.md, report.html and figures; return the blocks."""
    out = run.report_dir
    out.mkdir(parents=True, exist_ok=True)
    figs = {
        "fig4": fig4_maps(out / "fig4_maps.png", h),
        "fig7": fig7_routes(out / "fig7_routes.png", h, per, paths),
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
    write_json(run.results, results)
    blocks = report_blocks(run, results, figs)
    (out / "report.md").write_text(to_markdown(blocks))
    (out / "report.html").write_text(to_html(blocks, f"cabbie evaluation: {run.root}"))
    return blocks


def report_blocks(run: Run, results: dict[str, Any], figs: dict[str, str | None]) -> list[Block]:
    """Return the report's content."""
    r = results
    where = "the built-in city's true maps" if r["truth"] else "the GPS-built maps"
    split = (
        "test days (the run's split)" if r["split"] == "days" else "test taxis (taxis split by id)"
    )
    blocks: list[Block] = [
        ("h1", "cabbie evaluation: routes learned from experienced drivers"),
        (
            "p",
            f"Run {run.root}: {r['cases']:,} test trips of the {split} ({r['peak_cases']:,} "
            f"departing in a peak slot), {r['test_demos']:,} test demonstrations; step cap "
            f"{r['step_cap']} moves. Mean ± standard deviation over the training seeds of each "
            "model (a single seed shows no ±).",
        ),
        ("h2", "Table IV: our numbers beside the paper's (Beijing taxis)"),
        ("table", main_table(r)),
        (
            "p",
            "Top-1 / top-2: share of test demonstrations where the driver's move is the "
            "method's first (first two) choice; Dijkstra is read as a policy (actions ranked "
            "by move time plus remaining shortest time), which the paper does not report. "
            "Success: the route reaches the destination within the step cap. Saved time rate, "
            "eq. (14): (recorded duration - route time) / recorded duration over successful "
            "trips, the route timed on the departure slot's own map for every move (the "
            "paper's TTM invariant assumption); it compares a map estimate with a GPS "
            "duration, so it is not a saving anyone would see on the road.",
        ),
        ("h2", "Every method, scored on the traffic it meets"),
        (
            "p",
            f"TD saved time vs driver: the route and the driver's own route both timed on "
            f"{where} of the slots they pass through, (T_driver - T) / T_driver. TD regret: "
            "(T - T_oracle) / T_oracle against the time-dependent fastest route on those "
            "same maps. Blank GPS entries are filled with the fitting days' median of that "
            "slot, direction and cell, else the direction's median; the last column is the "
            "share of timed moves that had no true entry and used the filled GPS map instead.",
        ),
    ]
    for period, name in (
        ("all", "all trips"),
        ("peak", "peak departures"),
        ("offpeak", "off-peak"),
    ):
        blocks += [("p", f"{name}:"), ("table", extended_table(r, period))]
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
