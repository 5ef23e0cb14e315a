"""The before/after table of issue 11: the same cases against whichever cabbie is importable.

    python tests/fuzz/survey.py make CASES.json      # draw the cases once (hypothesis, seeded)
    PYTHONPATH=/tmp/orig/src python tests/fuzz/survey.py run CASES.json   # an old checkout
    python tests/fuzz/survey.py run CASES.json                            # this one

Only the CLI and the run's files are used, so an old checkout runs the same cases. Groups:
malformed input files, bad option values, damaged artifacts, and a re-ingest with other
settings killed after each of its file writes (a "mixed" run: the old command then keeps a
stage made with the other settings).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from fuzz.check import Verdict, ingest, judge
from fuzz.damage import BUILD, COMMANDS, DAMAGES, OPTIONAL, args_for, damaged_copy
from fuzz.formats import FORMATS, Written
from fuzz.options import OPTIONS, command_line

PER_FORMAT, PER_COMMAND = 25, 20


def _draw(strategy: st.SearchStrategy[Any], n: int) -> list[Any]:
    """Return ``n`` seeded draws of ``strategy`` (the same on every machine)."""
    out: list[Any] = []

    @settings(
        max_examples=n,
        derandomize=True,
        database=None,
        deadline=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def collect(x: Any) -> None:
        out.append(x)

    collect()
    return out[:n]


def make(path: Path) -> None:
    """Draw every case and write them to ``path`` (JSON)."""
    inputs = [
        {
            "fmt": w.fmt,
            "rows": w.rows,
            "files": {k: base64.b64encode(v).decode() for k, v in w.files.items()},
        }
        for fmt, strategy in FORMATS.items()
        for w in _draw(strategy, PER_FORMAT)
    ]
    options = [
        {"command": c, "args": args}
        for c in OPTIONS
        for args, _, _ in _draw(command_line(c), PER_COMMAND)
    ]
    path.write_text(json.dumps({"inputs": inputs, "options": options}))
    print(f"{len(inputs)} input files, {len(options)} option values -> {path}")


def _readers() -> set[str]:
    """Return the input formats this version reads (READERS; FORMATS in 71cf04a)."""
    for module in ("cabbie.ingest.readers", "cabbie.trajectories.readers"):
        try:
            mod = __import__(module, fromlist=["READERS"])
        except ImportError:
            continue
        return set(getattr(mod, "READERS", None) or getattr(mod, "FORMATS", ()))
    return set()


def _row(name: str, verdicts: list[Verdict], extra: str = "") -> str:
    c = Counter(v.outcome for v in verdicts)
    lost = sum(v.rows_lost for v in verdicts)
    return (
        f"| {name} | {len(verdicts)} | {c['crash']} | {c['clear']} | {c['unclear']} | {c['ok']} "
        f"| {lost} | {extra} |"
    )


def run(path: Path) -> None:
    """Run every case against the importable cabbie and print the table rows."""
    from cabbie.cli import app

    cases = json.loads(path.read_text())
    readers = _readers()
    tmp = Path(tempfile.mkdtemp(prefix="cabbie-survey-"))
    rows = [_inputs(app, cases["inputs"], readers, tmp)]
    base = _base_run(app, tmp / "base")
    rows.append(_options(app, cases["options"], base, tmp))
    rows.append(_artifacts(app, base, tmp))
    rows.append(_reingest(app, base, tmp))
    shutil.rmtree(tmp, ignore_errors=True)
    print("| group | cases | crashed | clear errors | unclear | ok | rows lost | notes |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))


def _inputs(app: Any, cases: list[dict[str, Any]], readers: set[str], tmp: Path) -> str:
    verdicts, skipped, crashes = [], Counter(), Counter()
    for i, case in enumerate(cases):
        if case["fmt"] not in readers:
            skipped[case["fmt"]] += 1
            continue
        files = {k: base64.b64decode(v) for k, v in case["files"].items()}
        v = ingest(app, Written(case["fmt"], files, case["rows"]), tmp / f"in{i}")
        verdicts.append(v)
        if v.outcome == "crash" or v.rows_lost:
            crashes[f"{case['fmt']}: {v.why[:60]}"] += 1
        shutil.rmtree(tmp / f"in{i}", ignore_errors=True)
    notes = "; ".join(f"{k} x{n}" for k, n in crashes.most_common(4))
    if skipped:
        notes += f" (no reader: {dict(skipped)})"
    return _row("malformed input files", verdicts, notes)


def _commands(app: Any) -> set[str]:
    """Return the names of the app's commands (and groups) in this version."""
    names = {c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands}
    return names | {g.name for g in app.registered_groups}


def _base_run(app: Any, run: Path) -> Path:
    for args in BUILD:
        if args[0] not in _commands(app):
            continue
        res = CliRunner().invoke(app, args_for(args, run))
        print(f"build {args[0]}: exit {res.exit_code}", file=sys.stderr)
    return run


def _options(app: Any, cases: list[dict[str, Any]], base: Path, tmp: Path) -> str:
    verdicts, crashes = [], Counter()
    for i, case in enumerate(cases):
        work = tmp / f"opt{i}"
        work.mkdir()
        (work / "taxi.txt").write_text("7,2008-06-03 08:00:00,116.39,39.91\n")
        # train runs on a run without maps: each value must be refused or reach the missing
        # file, both in one line (training itself would take minutes per value)
        run = str(work / "empty") if case["command"] == "train" else str(base)
        paths = {"RUN": run, "INPUT": str(work / "taxi.txt"), "OUT": str(work / "out")}
        args = [_sub(a, paths) for a in case["args"]]
        v = judge(CliRunner().invoke(app, args))
        verdicts.append(v)
        if v.outcome in {"crash", "unclear"}:
            crashes[f"{case['command']} {args[-2]}: {v.why[:50]}"] += 1
        shutil.rmtree(work, ignore_errors=True)
    return _row(
        "bad option values", verdicts, "; ".join(f"{k} x{n}" for k, n in crashes.most_common(4))
    )


def _sub(arg: str, paths: dict[str, str]) -> str:
    head, sep, tail = arg.partition("/")
    return paths[head] + sep + tail if head in paths else arg


def _artifacts(app: Any, base: Path, tmp: Path) -> str:
    verdicts, crashes, missing = [], Counter(), 0
    names = _commands(app)
    for command, (args, artifacts) in COMMANDS.items():
        if command not in names:
            continue
        for artifact in artifacts:
            for damage in DAMAGES:
                if damage == "missing" and artifact in OPTIONAL:
                    continue
                run = damaged_copy(base, tmp / "dmg", artifact, damage)
                if run is None:
                    missing += 1
                    continue
                res = CliRunner().invoke(app, args_for(args, run))
                v = judge(res)
                if v.outcome == "clear" and not any(p in v.why for p in Path(artifact).parts):
                    v = Verdict("unclear", why=v.why)  # refused, but not naming the file
                verdicts.append(v)
                if v.outcome in {"crash", "unclear"}:
                    crashes[f"{artifact} {damage}"] += 1
                shutil.rmtree(tmp / "dmg")
    notes = ", ".join(list(crashes)[:6]) + (", ..." if len(crashes) > 6 else "")
    return _row(
        "damaged artifacts",
        verdicts,
        notes + (f" ({missing} not in this version's run)" if missing else ""),
    )


class _Killed(BaseException):
    pass


def _reingest(app: Any, base: Path, tmp: Path) -> str:
    """--slot 60min, then --slot 20min 'killed' after its k-th file rename, then 60min again."""
    src = base / "input" / "fixes.parquet"

    def ingest_args(out: Path, slot: str) -> list[str]:
        where = ["--out", str(out), "--grid", "6x6", "--bbox", "beijing-4th-ring"]
        return [
            "ingest",
            str(src),
            "--format",
            "parquet",
            *where,
            "--tz",
            "Asia/Shanghai",
            "--slot",
            slot,
        ]

    ref = tmp / "ref60"
    CliRunner().invoke(app, ingest_args(ref, "60min"))
    real, n = os.replace, [0]

    def counting(a: Any, b: Any) -> None:
        real(a, b)
        n[0] += 1

    os.replace = counting
    CliRunner().invoke(app, ingest_args(tmp / "count", "20min"))
    os.replace = real
    verdicts, mixed = [], 0
    for k in range(n[0]):
        out = tmp / f"kill{k}"
        shutil.copytree(ref, out)
        done = [0]

        def dying(a: Any, b: Any, k: int = k, done: list[int] = done) -> None:
            if done[0] == k:
                raise _Killed
            real(a, b)
            done[0] += 1

        os.replace = dying
        try:
            CliRunner().invoke(app, ingest_args(out, "20min"))
        except _Killed:
            pass
        finally:
            os.replace = real
        v = judge(CliRunner().invoke(app, ingest_args(out, "60min")))
        if v.outcome == "ok" and _content(out) != _content(ref):
            mixed += 1
            v = Verdict("ok", rows_lost=0, why="mixed")
        verdicts.append(v)
    return _row("re-ingest killed after each write", verdicts, f"{mixed} mixed runs kept")


def _content(run: Path) -> dict[str, Any]:
    import numpy as np
    import pyarrow.parquet as pq

    got: dict[str, Any] = {}
    for t in ("points", "rejects", "trips", "moves", "demos"):
        got[t] = pq.read_table(run / f"{t}.parquet").to_pylist()
    with np.load(run / "ttm.npz") as z:
        got["ttm"] = {k: z[k].tobytes() for k in z.files if k != "cabbie_fingerprint"}
    return got


if __name__ == "__main__":
    {"make": make, "run": run}[sys.argv[1]](Path(sys.argv[2]))
