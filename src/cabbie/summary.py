"""The dataset summary printed by ``cabbie ingest`` and ``cabbie info`` (Rich tables)."""

from __future__ import annotations

from typing import Any

from rich.console import Console, Group
from rich.table import Table


def summary_tables(manifest: dict[str, Any]) -> Group:
    """Return Rich renderables: rows in/kept/rejected by reason, trips, moves, coverage by slot."""
    clean = manifest["stages"]["clean"]
    ttm = manifest["stages"].get("ttm", {})
    demos = manifest["stages"].get("demos", {})
    grid = manifest["grid"]
    cfg = manifest["config"]

    rows = Table(title=f"{manifest['format']} input: {manifest['input']}", show_header=True)
    rows.add_column("rows", justify="left")
    rows.add_column("count", justify="right")
    rows.add_column("share", justify="right")
    n_in = max(clean["rows_in"], 1)
    rows.add_row("rows in", f"{clean['rows_in']:,}", "100.0%")
    rows.add_row("kept", f"{clean['rows_kept']:,}", f"{100 * clean['rows_kept'] / n_in:.1f}%")
    for reason, n in clean["rejected"].items():
        rows.add_row(f"  rejected: {reason}", f"{n:,}", f"{100 * n / n_in:.1f}%")
    rows.add_row("header/blank lines (not rows)", f"{clean.get('lines_skipped', 0):,}", "")

    out = Table(title="trips, moves, maps", show_header=False)
    out.add_column("what")
    out.add_column("value", justify="right")
    out.add_row(
        "grid",
        f"{grid['rows']}x{grid['cols']} over lon {grid['min_lon']:.4f}.."
        f"{grid['max_lon']:.4f}, lat {grid['min_lat']:.4f}..{grid['max_lat']:.4f}",
    )
    out.add_row("fixes in kept trips", f"{clean.get('fixes_in_trips', 0):,}")
    out.add_row("trips kept", f"{clean['trips']:,}")
    out.add_row(
        f"trips dropped (< {cfg['min_cells']} cells)", f"{clean.get('trips_too_short', 0):,}"
    )
    out.add_row("moves", f"{clean['moves']:,}")
    out.add_row("demonstrations", f"{demos.get('rows', 0):,}")
    out.add_row(
        "days x slots",
        f"{ttm.get('days', 0)} x {ttm.get('slots', 0)} ({cfg['slot_s'] // 60} min, {cfg['tz']})",
    )
    seconds = sum(s.get("seconds", 0.0) for s in manifest["stages"].values())
    out.add_row("ingest time", f"{seconds:.1f} s")

    cov = _coverage_table(ttm.get("coverage_by_slot", []), cfg["hours"][0], cfg["slot_s"])
    return Group(rows, out, cov)


def print_summary(manifest: dict[str, Any], console: Console | None = None) -> None:
    """Print the summary of a run's manifest."""
    (console or Console()).print(summary_tables(manifest))


def _coverage_table(coverage: list[float], start_h: float, slot_s: int) -> Table:
    """One row per slot, or per hour (mean of its slots) when a day has more than 12 slots."""
    per_row = 1 if len(coverage) <= 12 else max(1, 3600 // slot_s)
    what = "slot" if per_row == 1 else "hour (mean of its slots)"
    cov = Table(title=f"share of (cell, direction) entries with data, per {what}")
    cov.add_column("local time")
    cov.add_column("coverage", justify="right")
    for i in range(0, len(coverage), per_row):
        minutes = int(start_h * 60 + i * slot_s // 60)
        chunk = coverage[i : i + per_row]
        cov.add_row(
            f"{minutes // 60:02d}:{minutes % 60:02d}", f"{100 * sum(chunk) / len(chunk):.1f}%"
        )
    return cov
