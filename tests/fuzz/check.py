"""Running a generated input through `cabbie ingest` and judging what came out.

Version-agnostic (the CLI and the run's files only), so ``survey.py`` can judge an old checkout.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
from typer.testing import CliRunner

from cabbie.ingest.readers import READERS
from fuzz.formats import BBOX_ARG, Written


@dataclass
class Verdict:
    """What a command did: 'ok', 'clear', 'unclear' or 'crash'; rows lost (ingest); why."""

    outcome: str
    rows_lost: int = 0
    why: str = ""


def judge(res: Any) -> Verdict:
    """Return the verdict on a CliRunner result: exit 0, a clear exit 2 (cabbie's one
    ``error:`` line, or Typer's usage panel naming the option), or a traceback."""
    if res.exit_code == 0:
        return Verdict("ok")
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        return Verdict("crash", why=f"{type(res.exception).__name__}: {res.exception}"[:300])
    errors = [line for line in res.output.splitlines() if line.startswith("error:")]
    usage = "Invalid value for" in res.output or "Usage:" in res.output  # Typer's own refusal
    if res.exit_code == 2 and (len(errors) == 1 or usage) and "Traceback" not in res.output:
        return Verdict("clear", why=(errors or [res.output.strip()])[0][:300])
    return Verdict("unclear", why=res.output[-300:])


def write_input(w: Written, root: Path) -> Path:
    """Write ``w``'s files under ``root``/input; return the path to give ingest."""
    base = root / "input"
    for name, data in w.files.items():
        path = base / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    only = next(iter(w.files))
    return base / only if len(w.files) == 1 and "/" not in only else base


def ingest(app: Any, w: Written, root: Path, *extra: str) -> Verdict:
    """Ingest ``w`` into ``root``/run; return the verdict, with the rows that were lost.

    Rows lost: |lines written - rows_in| plus the rows neither kept nor rejected with a reason.
    """
    src, out = write_input(w, root), root / "run"
    args = ["ingest", str(src), "--format", w.fmt, "--out", str(out), "--bbox", BBOX_ARG]
    args += ["--grid", "4x4", *(["--columns", w.columns] if w.columns else []), *extra]
    if READERS[w.fmt].default_tz is None and "--tz" not in extra:
        args += ["--tz", "UTC"]  # csv, parquet: a format of no city needs its zone
    verdict = judge(CliRunner().invoke(app, args))
    if verdict.outcome != "ok":
        return verdict
    clean = json.loads((out / "manifest.json").read_text())["stages"]["clean"]
    rejects = pq.read_table(out / "rejects.parquet", columns=["reason"])
    kept = pq.read_metadata(out / "points.parquet").num_rows
    with_reason = len(rejects) - rejects["reason"].null_count
    lost = abs(w.rows - clean["rows_in"]) + max(clean["rows_in"] - kept - with_reason, 0)
    if clean["rows_in"] != clean["rows_kept"] + clean["rows_rejected"]:
        lost = max(lost, 1)
    why = f"wrote {w.rows} rows; rows_in {clean['rows_in']}, kept {kept}, rejected {with_reason}"
    return Verdict("ok", rows_lost=lost, why=why)
