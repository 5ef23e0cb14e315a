"""The before/after table of issue 29: the cases of ``cases29.py`` against whichever cabbie is
importable.

    PYTHONPATH=OLD/src python tests/fuzz/survey29.py SERVED_RUN SUMO_RUN  # the old checkout
    PYTHONPATH=src python tests/fuzz/survey29.py SERVED_RUN SUMO_RUN      # this one

SERVED_RUN: tests/test_serve.py's trained city (``build_served_run``); SUMO_RUN: a tiny SUMO
city with a finished `cabbie loop --router dijkstra` (``make_sumo_run`` builds one). Both are
only copied, never changed. ``--no-sumo`` leaves out the cases that simulate.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz.cases29 import (
    Verdict,
    cli,
    loop_args,
    run_cli,
    run_http,
    run_ingest_cases,
    run_loop_cases,
    run_serve_artifacts,
    run_simulate,
)


def make_sumo_run(out: Path) -> Path:
    """Build the tiny SUMO city of tests/test_loop.py with one finished loop."""
    from cabbie.run import Run
    from cabbie.simulate.sumo import scenario
    from cabbie.simulate.sumo.config import tiny_spider

    cfg = tiny_spider(days=10, fares_per_day=570, incidents_per_day=1.0)
    scenario.simulate_sumo(cfg, out, say=lambda m: None)
    Run(out).split(10)
    res = cli(*loop_args(out))
    assert res.exit_code == 0, res.output
    return out


def row(group: str, verdicts: list[tuple[str, Verdict]]) -> str:
    c = Counter(v.outcome for _, v in verdicts)
    lost = sum(v.lost for _, v in verdicts)
    return (f"| {group} | {len(verdicts)} | {c['crash']} | {c['clear']} | {c['unclear']} | "
            f"{c['ok']} | {lost} |")  # fmt: skip


def main() -> None:
    from fastapi.testclient import TestClient

    from cabbie.serve.app import create_app
    from cabbie.serve.service import load_service

    served, sumo_run = Path(sys.argv[1]), Path(sys.argv[2])
    sumo = "--no-sumo" not in sys.argv
    if sumo and not (sumo_run / "loop" / "sims").is_dir():
        make_sumo_run(sumo_run)
    tmp = Path(tempfile.mkdtemp(prefix="cabbie-survey29-"))
    service = load_service(served)
    client = TestClient(create_app(service), raise_server_exceptions=False)
    groups = {
        "serve HTTP": run_http(client, service),
        "serve artifacts": run_serve_artifacts(served, tmp / "art"),
        "loop": run_loop_cases(sumo_run, served, tmp / "loop") if sumo else [],
        "simulate": run_simulate(served, tmp / "sim", sumo),
        "CLI": run_cli(served),
        "ingest (Cabspotting)": run_ingest_cases(tmp / "ing"),
    }
    shutil.rmtree(tmp, ignore_errors=True)
    for group, verdicts in groups.items():
        for name, v in verdicts:
            print(json.dumps({"group": group, "case": name, "outcome": v.outcome,
                              "lost": v.lost, "why": v.why[:150]}))  # fmt: skip
    print("| group | cases | crashed | clear | unclear | ok | data lost |")
    print("|---|---|---|---|---|---|---|")
    for group, verdicts in groups.items():
        print(row(group, verdicts))


if __name__ == "__main__":
    main()
